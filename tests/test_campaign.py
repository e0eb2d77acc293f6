"""Experiment campaigns (issue 12): the spec, one run, the store, and the smoke campaign on Ray.

The smoke campaign (campaigns/smoke.yaml: 4 runs of 1 s) runs through the command line on a local
Ray instance (2 workers), on a local ``ray start --head`` cluster through ``--ray`` (1 worker), and
interrupted after one run then resumed (2 workers): the tables are the same run for run. The
head is started with its own temp dir, on loopback, on free ports, and stopped by its PID (its
process group, then any process still holding its temp dir) at teardown, also on failure.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import _free
from shared.errors import ConfigError, WbmpcError

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "campaigns" / "smoke.yaml"
RUN_TIMEOUT_S = 900           # one CLI call on a loaded machine


def _spec(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "spec.yaml"
    p.write_text(text)
    return p


BASE = """name: t
seed: 3
runs: 2
duration_s: 0.5
commands: {vx: [0.0, 0.4], vy: [0.0, 0.0], wz: [-0.2, 0.2]}
"""


# ----------------------------------------------------------------------------- the spec
def test_spec_expands_the_grids_into_paired_runs(tmp_path):
    from wbmpc.campaign.spec import expand, identity_hash, load_spec
    spec = load_spec(_spec(tmp_path, BASE + "grids:\n  - {admm_iters: [10, 20], inertia_pct: [0, 30]}\n"
                                            "  - {admm_iters: [20], delay_s: [0, 0.01]}\n"))
    jobs, ident = expand(spec)
    # 4 cells of the first grid, then delay 0 (delay 0.01, the config's, is a cell of the first grid)
    assert [j.factors["admm_iters"] for j in jobs[::2]] == [10, 10, 20, 20, 20]
    assert len(jobs) == 10 and len({j.run_id for j in jobs}) == 10
    assert [j.seed for j in jobs[:2]] == [3, 4]
    assert jobs[0].command == jobs[2].command != jobs[1].command      # same seed, same command in every cell
    assert all(0.0 <= j.command[0] <= 0.4 and j.command[1] == 0.0 for j in jobs)
    assert jobs[0].config.planner.nmpc.admm_iters == 10 and jobs[-1].config.lockstep.delay_s == 0.0
    assert jobs[0].config.lockstep.delay_s == 0.01 and jobs[2].config.planner.nmpc.admm_iters == 10
    assert identity_hash(ident) == identity_hash(expand(load_spec(spec.path))[1])


def test_spec_sets_the_cbf_and_the_collision_model_of_each_cell(tmp_path):
    from wbmpc.campaign.spec import expand, load_spec
    spec = load_spec(_spec(tmp_path, BASE + "grids:\n  - {cbf: [false, true], collision_model: [simple, full]}\n"))
    jobs, _ = expand(spec)
    got = [(j.factors["cbf"], j.factors["collision_model"], j.config.planner.nmpc.cbf,
            j.config.planner.nmpc.collision) for j in jobs[::2]]
    assert got == [(False, "simple", False, "simple"), (False, "full", False, "full"),
                   (True, "simple", True, "simple"), (True, "full", True, "full")]
    assert len({j.cell for j in jobs}) == 4 and jobs[0].command == jobs[2].command


def test_spec_sets_the_collision_method_of_each_cell(tmp_path):
    from wbmpc.campaign.spec import expand, load_spec
    spec = load_spec(_spec(tmp_path, BASE + "grids:\n  - {collision_method: [constraint, barrier]}\n"))
    jobs, _ = expand(spec)
    got = [(j.factors["collision_method"], j.config.planner.nmpc.collision_method) for j in jobs]
    assert sorted(set(got)) == [("barrier", "barrier"), ("constraint", "constraint")]
    assert len({j.cell for j in jobs}) == 2 and len({j.run_id for j in jobs}) == len(jobs)


@pytest.mark.parametrize("grid, message", [
    ("{cbf: [false, 1]}", "1 is not a level of this factor (false or true); supported: false, true"),
    ("{collision_model: [spheres]}", "\"spheres\" is not a level of this factor (simple or full); supported: \"simple\", \"full\""),
    ("{delay_s: [0, measured]}", "measured: not supported yet"),
    ("{admm_iters: [0]}", "ADMM iterations must be at least 1"),
    ("{inertia_pct: [10, 10]}", "a level is given twice"),
    ("{gain: [1]}", "unknown key; valid keys: admm_iters, inertia_pct, dt_s, delay_s, cbf, collision_model, "
                    "collision_method"),
    ("{collision_method: [penalty]}", "\"penalty\" is not a level of this factor (constraint or barrier); "
                                      "supported: \"constraint\", \"barrier\""),
])
def test_spec_rejects_levels_not_supported(tmp_path, grid, message):
    from wbmpc.campaign.spec import load_spec
    with pytest.raises(ConfigError, match="spec.yaml:7") as e:
        load_spec(_spec(tmp_path, BASE + f"grids:\n  - {grid}\n"))
    assert message in str(e.value)


def test_spec_rejects_a_dt_off_the_horizon(tmp_path):
    from wbmpc.campaign.spec import expand, load_spec
    with pytest.raises(ConfigError, match="dt_s 0.03: the horizon 0.8 s is not a whole number of knots"):
        expand(load_spec(_spec(tmp_path, BASE + "grids:\n  - {dt_s: [0.025, 0.03]}\n")))


# ----------------------------------------------------------------------------- the plant's model error
def test_inertia_randomisation_changes_only_the_plants_model():
    import mujoco
    from services.motor_sim.model_error import inertia_draws, randomize_inertia
    from shared.robot import MODEL_PATH
    m0 = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    draws = inertia_draws(m0.nbody, np.random.default_rng([5, 1]))
    m10, m40 = (mujoco.MjModel.from_xml_path(str(MODEL_PATH)) for _ in range(2))
    randomize_inertia(m10, 0.10, draws)
    randomize_inertia(m40, 0.40, draws)
    r10 = m10.body_mass[1:] / m0.body_mass[1:] - 1
    r40 = m40.body_mass[1:] / m0.body_mass[1:] - 1
    assert np.all(np.abs(r10) <= 0.10) and np.abs(r40).max() > 0.2
    np.testing.assert_allclose(r40, 4 * r10, rtol=1e-9)          # same directions, 4x the size
    np.testing.assert_allclose(m40.body_ipos[1:], m0.body_ipos[1:] * (1 + 0.4 * draws[:, 1:4]))
    np.testing.assert_allclose(m40.body_inertia[1:], m0.body_inertia[1:] * (1 + 0.4 * draws[:, 4:5]))
    i = m40.body_inertia[1:]
    assert np.all(i.sum(axis=1) - 2 * i.max(axis=1) >= -1e-12)    # still physical (triangle inequality)
    assert m40.body_mass[0] == m0.body_mass[0] and np.array_equal(m40.body_pos, m0.body_pos)
    m0b = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    randomize_inertia(m0b, 0.0, draws)
    assert np.array_equal(m0b.body_mass, m0.body_mass)
    with pytest.raises(WbmpcError, match="fraction must be in"):
        randomize_inertia(m0b, 1.2, draws)


# ----------------------------------------------------------------------------- one run
@pytest.mark.parametrize("backend", ["riccati", "osqp"])
def test_a_reused_nmpc_and_no_wire_give_the_same_trajectory_as_a_new_planner(backend):
    """The worker's two savings change nothing: a loaded NMPC reset after another run plans as a
    new one, and handing messages over without encode/decode is the same trajectory, bit for bit."""
    from shared.config import load_stack_config
    from shared.messages import VelocityCommand
    from wbmpc.campaign.worker import PlannerCache
    from wbmpc.harness import run_inproc
    cfg = load_stack_config(None, sets=(f"planner.nmpc.qp_backend={backend}",), mode="lockstep")
    walk = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.4, vy=0.1, wz=0.3, height=0.65)
    other = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=-0.3, vy=0.0, wz=-0.5, height=0.62)
    new = run_inproc(cfg, ((0.0, walk),), 0.3)                              # a new planner, on the wire
    cache = PlannerCache()
    make = cache.factory(cfg.lockstep.delay_s, (cfg.motor_sim.kp, cfg.motor_sim.kd))
    run_inproc(cfg, ((0.0, other),), 0.3, make_planner=make, wire=False)
    first = cache.last
    reused = run_inproc(cfg, ((0.0, walk),), 0.3, make_planner=make, wire=False)
    assert cache.last is first and cache.builds == 1
    t0, q0, v0 = new.arrays()
    t1, q1, v1 = reused.arrays()
    assert np.array_equal(t0, t1) and np.array_equal(q0, q1) and np.array_equal(v0, v1)
    assert new.plan_total_ms and len(new.plan_t0_ns) == len(reused.plan_t0_ns)


def test_foot_distance_is_the_planners_simple_model_at_the_nominal_stance():
    from shared.config import load_stack_config
    from shared.robot.stance import nominal_qpos
    from wbmpc.campaign.run import FootDistance
    cfg = load_stack_config(None)
    q = nominal_qpos(cfg.planner.stance)
    d = FootDistance()(q)
    assert 0.15 < d < 0.17                    # feet side by side, 0.158 m between their centre lines
    q2 = q.copy()
    q2[1] += 0.3                              # the base moved: the distance between the feet is the same
    assert FootDistance()(q2) == pytest.approx(d, abs=1e-9)


# ----------------------------------------------------------------------------- the store
def test_the_store_is_append_only_and_survives_a_torn_last_line(tmp_path):
    from wbmpc.campaign.run import MEASURED, OUTCOME
    from wbmpc.campaign.store import Store, read_table
    s = Store(tmp_path)
    s.create({"name": "t", "runs": 3})
    row = {k: None for k in OUTCOME + MEASURED}
    s.open()
    for i in (1, 0):
        s.append({**row, "index": i, "run_id": f"r{i}", "success": bool(i), "cpu_s": 1.0 + i})
    s.close()
    with open(tmp_path / "runs.jsonl", "ab") as f:
        f.write(b'{"index": 2, "run_id": "r2", "succ')             # a crash while writing
    assert [r["run_id"] for r in s.rows()] == ["r1", "r0"]
    s.open()
    s.append({**row, "index": 2, "run_id": "r2", "success": False})
    s.close()
    assert [r["run_id"] for r in s.rows()] == ["r1", "r0", "r2"]
    s.write_table()
    t = read_table(tmp_path)
    assert t.column("run_id").to_pylist() == ["r0", "r1", "r2"]     # campaign order, not finish order
    assert t.column("success").to_pylist() == [False, True, False]


# ----------------------------------------------------------------------------- the smoke campaign on Ray
def _cli(*args: str, timeout: float = RUN_TIMEOUT_S, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wbmpc.cli", "campaign", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


def _outcomes(out: Path) -> list[dict]:
    from wbmpc.campaign.run import OUTCOME
    from wbmpc.campaign.store import read_table
    t = read_table(out)
    return [{k: r[k] for k in OUTCOME} for r in t.to_pylist()]


def _port_block(n: int) -> int:
    rng = np.random.default_rng(os.getpid() ^ time.monotonic_ns())
    for _ in range(200):
        base = int(rng.integers(41000, 60000 - n))
        if all(_free(base + i) for i in range(n)):
            return base
    raise RuntimeError("no free port block on 127.0.0.1")


def _holding(marker: str) -> list[int]:
    """PIDs of the processes whose command line names ``marker`` (our head's own temp dir)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and int(p.name) != os.getpid():
            try:
                if marker in (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


@pytest.fixture(scope="module")
def ray_head():
    """A local Ray cluster head (``ray start --head --block``) on 127.0.0.1, with token
    authentication (a token of its own, given to the drivers in their environment):
    (its address, the drivers' environment)."""
    import secrets
    tmp = tempfile.mkdtemp(prefix="wbmpc-rayhead-", dir="/tmp")
    b = _port_block(24)
    client = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    env = {**client, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}
    cmd = [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
           f"--port={b}", f"--node-manager-port={b + 1}", f"--object-manager-port={b + 2}",
           f"--runtime-env-agent-port={b + 3}", f"--dashboard-agent-grpc-port={b + 4}",
           f"--dashboard-agent-listen-port={b + 5}", f"--metrics-export-port={b + 6}",
           f"--min-worker-port={b + 8}", f"--max-worker-port={b + 23}",
           "--num-cpus=2", "--num-gpus=0", "--include-dashboard=false", "--disable-usage-stats",
           f"--temp-dir={tmp}", "--object-store-memory=80000000"]
    log = open(Path(tmp) / "ray-start.log", "w")
    head = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while "Ray runtime started" not in (Path(tmp) / "ray-start.log").read_text():
            if head.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"ray start --head did not come up: {(Path(tmp) / 'ray-start.log').read_text()[-2000:]}")
            time.sleep(0.5)
        yield f"127.0.0.1:{b}", client
    finally:
        if head.poll() is None:
            head.send_signal(signal.SIGTERM)        # `ray start --block` stops every process it started
            try:
                head.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass
        for sig in (signal.SIGTERM, signal.SIGKILL):        # stragglers: our process group, our temp dir
            try:
                os.killpg(head.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
            for pid in _holding(tmp):
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            time.sleep(1.0)
        if head.poll() is None:
            head.kill()
        head.wait(timeout=10)
        log.close()
        left = _holding(tmp)
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
        assert not left, f"Ray processes of the test head still running: {left}"


@pytest.fixture(scope="module")
def local_smoke(tmp_path_factory):
    """The smoke campaign on a local Ray instance with 2 workers: its folder."""
    out = tmp_path_factory.mktemp("campaign") / "local"
    r = _cli("run", str(SMOKE), "--out", str(out), "--workers", "2")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "4 of 4 runs done" in r.stderr
    return out


@pytest.mark.slow
@pytest.mark.timeout(1200)      # a loaded machine; about a minute on a quiet one
def test_smoke_campaign_is_the_same_with_other_workers_and_through_a_cluster(local_smoke, ray_head, tmp_path):
    address, env = ray_head
    rows = _outcomes(local_smoke)
    assert len(rows) == 4 and [r["index"] for r in rows] == [0, 1, 2, 3]
    assert {(r["admm_iters"], r["inertia_pct"]) for r in rows} == {(10, 0), (10, 20), (20, 0), (20, 20)}
    assert all(r["error"] == "" and r["sim_time_s"] > 0 for r in rows)
    out = tmp_path / "cluster"
    r = _cli("run", str(SMOKE), "--out", str(out), "--ray", address, "--workers", "1", env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"on Ray at {address}" in r.stderr
    assert _outcomes(out) == rows                       # 1 worker, reused NMPCs, cluster: the same table
    s = _cli("status", str(out), "--json", timeout=120)
    st = json.loads(s.stdout)
    assert st["done"] == 4 and st["remaining"] == 0 and st["cost"]["runs_per_core_hour"] > 0


@pytest.mark.slow
@pytest.mark.timeout(1200)      # a loaded machine; about a minute on a quiet one
def test_an_interrupted_campaign_resumes_to_the_same_table(local_smoke, ray_head, tmp_path):
    address, env = ray_head
    out = tmp_path / "resumed"
    r = _cli("run", str(SMOKE), "--out", str(out), "--ray", address, "--workers", "2", "--max-runs", "1", env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "1 of 4 runs done" in r.stderr and "--resume" in r.stderr
    s = _cli("status", str(out), timeout=120)
    assert "1 of 4 runs done (3 to go)" in s.stdout
    r = _cli("run", str(SMOKE), "--out", str(out), "--ray", address, "--workers", "2", env=env)
    assert r.returncode != 0 and "--resume to go on" in r.stderr       # never overwritten by accident
    r = _cli("run", str(SMOKE), "--out", str(out), "--ray", address, "--workers", "2", "--resume", env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "1 done, 3 to run now" in r.stderr
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 4 and len({json.loads(x)["run_id"] for x in lines}) == 4   # nothing ran twice
    assert _outcomes(out) == _outcomes(local_smoke)


@pytest.mark.slow
@pytest.mark.timeout(1200)      # a loaded machine; about a minute on a quiet one
def test_the_report_writes_the_plots_and_the_summary(local_smoke, tmp_path):
    r = _cli("report", str(local_smoke), "--out", str(tmp_path / "rep"), timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("success_vs_admm_by_inertia.png", "success_vs_admm_by_dt.png", "success_vs_admm_by_delay.png",
                 "cbf_outcomes.png"):
        data = (tmp_path / "rep" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    md = (tmp_path / "rep" / "summary.md").read_text()
    rows = _outcomes(local_smoke)
    ok = {(r["admm_iters"], r["inertia_pct"]): r["success"] for r in rows}
    cell = lambda a, i: f"{int(ok[(a, i)])}/1 ({100 * int(ok[(a, i)])} %)"     # noqa: E731
    assert f"| +-0 % | {cell(10, 0.0)} | {cell(20, 0.0)} |" in md
    assert f"| +-20 % | {cell(10, 20.0)} | {cell(20, 20.0)} |" in md
    assert "runs per core-hour" in md and "CBF on: not run" in md


@pytest.mark.parametrize("path", sorted((ROOT / "campaigns").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_spec_loads_and_expands_into_distinct_runs(path):
    from wbmpc.campaign.spec import expand, load_spec
    spec = load_spec(path)
    jobs, _ = expand(spec)
    cells = {j.cell for j in jobs}
    assert len(jobs) == spec.runs * len(cells) > 0
    assert len({j.run_id for j in jobs}) == len(jobs)


def test_the_cbf_comparison_counts_only_admm_levels_run_both_ways_and_the_cost_is_per_level():
    from wbmpc.campaign.report import cbf_counts, cost_by_admm
    from wbmpc.campaign.spec import FACTORS
    base = {f: 0 for f in FACTORS}

    def row(admm, cbf, success, fell=False, collided=False, cpu=6.0, setup=0.0, **other):
        return {**base, "admm_iters": admm, "cbf": cbf, **other, "success": success, "fell": fell,
                "self_collision": collided, "cpu_s": cpu, "setup_s": setup, "sim_time_s": 6.0}

    rows = [row(20, False, False, collided=True), row(20, True, True), row(20, True, False, fell=True),
            row(50, True, True, cpu=9.0),                       # CBF on only: left out of the comparison
            row(200, False, False, collided=True, cpu=12.0), row(200, True, True, cpu=12.0, setup=3.0),
            row(20, False, True, inertia_pct=20)]               # another factor off its base level
    data = cbf_counts(rows, base)
    assert list(data) == [20, 200]
    assert data[20] == {False: {"runs": 1, "success": 0, "fell": 0, "self_collision": 1},
                        True: {"runs": 2, "success": 1, "fell": 1, "self_collision": 0}}
    assert data[200][True] == {"runs": 1, "success": 1, "fell": 0, "self_collision": 0}
    only_on = [r for r in rows if r["cbf"]]
    assert list(cbf_counts(only_on, base)) == [20, 50, 200]     # no level run both ways: every level
    cost = cost_by_admm(rows)                                   # the run with an NMPC build left out
    assert cost[20] == (4, 6.0, 1.0) and cost[50] == (1, 9.0, 1.5) and cost[200] == (1, 12.0, 2.0)
