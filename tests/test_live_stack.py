"""The live stack as a user drives it: found from its run folder (also with ACL), `wbmpc status`
from the services' diag, a fall noted once, `wbmpc reset` to a new episode, `wbmpc view`."""
from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shared.config import REPO_ROOT, load_stack_config
from shared.errors import WbmpcError
from shared.messages import Diag, Push, Setpoint
from shared.robot.layout import NJ
from shared.robot.stance import nominal_qpos
from services.motor_sim.step import MotorSimStep
from wbmpc.status import format_report, report
from wbmpc.view import find_recording, viewer_command

CFG = load_stack_config()


# --------------------------------------------------------------------------- pure parts
def _diag(service: str, **values) -> Diag:
    return Diag(seq=0, t_ns=1, service=service, values=values)


def test_status_report_is_what_the_diags_say():
    diags = {"motor_sim": _diag("motor_sim", sim_time_s=12.5, run_sim_time_s=40.25, episode=2,
                                realtime_factor=0.61, fell=True, fell_at_s=11.75, falls=2,
                                torso_height_m=0.21, base_vx=0.3, base_vy=-0.05, base_wz=0.125,
                                cpu_cores=0.93),
             "planner": _diag("planner", rate_hz=47.0, total_ms=18.5, mode="nmpc", plans=900,
                              episode_plans=300, overruns=4, cmd_received=3, push_steps=2, cmd_vx=0.35, cmd_vy=0.0,
                              cmd_wz=-0.2, cmd_height=0.6, coarse=1, coarse_plans=120, coarse_switches=3),
             "interpolator": _diag("interpolator", fallback=True, fallback_ticks=17,
                                   episode_fallback_ticks=5)}
    r = report({"planner": "RUNNING", "motor_sim": "RUNNING"}, diags, "/runs/x", {"base_port": 27000,
                                                                                 "acl": True})
    assert r["services"] == {"planner": "RUNNING", "motor_sim": "RUNNING"}
    assert (r["sim_time_s"], r["run_sim_time_s"], r["episode"], r["realtime_factor"]) == (12.5, 40.25, 2, 0.61)
    assert (r["fell"], r["fell_at_s"], r["falls"], r["torso_height_m"]) == (True, 11.75, 2, 0.21)
    assert r["base_velocity"] == {"vx": 0.3, "vy": -0.05, "wz": 0.125}
    assert r["command"] == {"vx": 0.35, "vy": 0.0, "wz": -0.2, "height": 0.6}
    assert r["planner"]["rate_hz"] == 47.0 and r["planner"]["tick_ms"] == 18.5
    assert r["planner"]["push_steps"] == 2
    assert (r["planner"]["coarse"], r["planner"]["coarse_plans"], r["planner"]["coarse_switches"]) == (True, 120, 3)
    assert r["interpolator"]["fallback"] is True and r["interpolator"]["episode_fallback_ticks"] == 5
    # cpu_cores where a diag has it; None (printed "-") where it does not
    assert r["cpu_cores"] == {"planner": None, "interpolator": None, "motor_sim": 0.93, "recorder": None}
    text = format_report(r)
    for part in ("fell: yes (at t = 11.750 s)", "vx +0.300", "vx +0.350", "47.0 Hz, tick 18.5 ms",
                 "fallback: yes", "episode 2", "no diag from: recorder", "ACL on", "push steps 2",
                 "NMPC coarse (slow ticks), coarse plans 120, switches 3"):
        assert part in text, (part, text)
    # a stack that has not fallen has no fall time; a planner without the coarse NMPC says nothing of it
    diags["motor_sim"] = _diag("motor_sim", fell=False, fell_at_s=-1.0)
    diags["planner"] = _diag("planner", mode="static")
    r = report({}, diags)
    assert r["fell_at_s"] is None and r["planner"]["coarse"] is None and "NMPC" not in format_report(r)


def _tick(step: MotorSimStep, n: int, pushes=()) -> None:
    for i in range(n):
        step.tick([], pushes if i == 0 else ())


def test_motor_sim_notes_a_fall_once_and_reset_starts_a_new_episode_at_the_nominal_stance():
    step = MotorSimStep(CFG, lockstep=False)
    _tick(step, 10)
    assert step.figures()["fell_at_s"] == -1.0
    push = Push(seq=0, t_ns=0, t_apply_ns=0, body="base", force=np.array([0.0, 300.0, 0.0]),
                torque=np.zeros(3), duration_s=0.3)
    _tick(step, 2500, [push])
    f = step.figures()
    assert f["fell"] and 0.01 < f["fell_at_s"] < 2.51 and f["falls"] == 1, f
    notes = [t for _, t in step.notes.drain() if "fell at" in t]
    assert len(notes) == 1 and f"fell at t = {f['fell_at_s']:.3f} s" in notes[0], notes
    t_before = step.t_ns
    step.reset()
    f = step.figures()
    assert (f["sim_time_s"], f["fell"], f["fell_at_s"], f["episode"], f["falls"]) == (0.0, False, -1.0, 2, 1)
    assert f["run_sim_time_s"] == pytest.approx(t_before * 1e-9)
    assert np.allclose(step.plant.qpos, nominal_qpos(CFG.planner.stance))
    assert np.allclose(step.plant.qvel, 0.0) and not step.plant.pushes
    # a setpoint of the old clock (from after the current time) is dropped, a current one is used
    z = np.zeros(NJ)
    old = Setpoint(seq=9, t_ns=t_before, plan_seq=0, fallback=False, q_des=z, qd_des=z, tau_ff=z, kp=z, kd=z)
    step.tick([old])
    assert step.counts["setpoints_future"] == 1 and step.last_sp is None
    new = Setpoint(seq=10, t_ns=step.t_ns, plan_seq=0, fallback=False, q_des=z, qd_des=z, tau_ff=z, kp=z, kd=z)
    step.tick([new])
    assert step.last_sp is new and step.figures()["run_sim_time_s"] == pytest.approx(
        t_before * 1e-9 + 0.002)


def test_view_finds_the_newest_recording_and_listens_on_loopback_only(tmp_path, monkeypatch):
    monkeypatch.setenv("WBMPC_RUNS", str(tmp_path))
    with pytest.raises(WbmpcError, match="no recording under"):
        find_recording(None)
    for i, name in enumerate(("20260101-000000-a", "20260101-000001-b")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "recording.rrd").write_bytes(b"x")
        os.utime(tmp_path / name / "recording.rrd", (1000 + i, 1000 + i))
    (tmp_path / "20260101-000001-b" / "recording.0001.rrd").write_bytes(b"x")
    os.utime(tmp_path / "20260101-000001-b" / "recording.0001.rrd", (1002, 1002))
    b = tmp_path / "20260101-000001-b"
    assert find_recording(None) == [(b / "recording.rrd").resolve(), (b / "recording.0001.rrd").resolve()]
    assert find_recording("20260101-000000-a") == [(tmp_path / "20260101-000000-a" / "recording.rrd").resolve()]
    assert find_recording(str(b / "recording.rrd")) == [(b / "recording.rrd").resolve()]
    with pytest.raises(WbmpcError, match="no such recording"):
        find_recording("nope")
    cmd = viewer_command("r.rrd", web=True, port=19876, web_port=19090)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "--web-viewer" in cmd
    for bad in ("0.0.0.0", "::", "192.0.2.1", "localhost"):
        with pytest.raises(WbmpcError, match="loopback address only"):
            viewer_command("r.rrd", web=True, bind=bad)


# --------------------------------------------------------------------------- a real stack
def _wbmpc(env, *argv, timeout=60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wbmpc.cli", *argv], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _status(env) -> dict:
    p = _wbmpc(env, "status", "--json")
    assert p.returncode == 0, (p.stdout, p.stderr)
    return json.loads(p.stdout)


def _until(env, pred, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        r = _status(env)
        if pred(r) or time.monotonic() > deadline:
            return r
        time.sleep(0.5)


def _stop_supervisords(runs: Path) -> None:
    """Every supervisord still running for a run under ``runs``, by PID: asked first (SIGTERM: it
    stops its services), killed if it has not gone in 30 s (a SIGKILL alone leaves the services)."""
    for pidfile in runs.glob("*/supervisord.pid"):
        try:
            pid = int(pidfile.read_text().strip())
            os.kill(pid, signal.SIGTERM)
            end = time.monotonic() + 30
            while time.monotonic() < end and Path(f"/proc/{pid}").exists():
                time.sleep(0.2)
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, ValueError, OSError):
            pass


@pytest.fixture
def runs_env(tmp_path):
    env = {**os.environ, "WBMPC_RUNS": str(tmp_path / "runs")}
    yield env
    # stop what the test started: `wbmpc down`, then supervisord by PID if still alive
    _wbmpc(env, "down", timeout=90)
    _stop_supervisords(tmp_path / "runs")


def test_status_without_a_stack_says_so_and_exits_3(runs_env):
    for argv in (("status",), ("status", "--json"), ("reset",)):
        p = _wbmpc(runs_env, *argv)
        assert p.returncode == 3 and "no stack is running" in p.stderr, (argv, p)


@pytest.mark.slow
def test_acl_stack_found_without_flags_status_fall_reset_and_new_episode(runs_env, base_port, monkeypatch):
    p = _wbmpc(runs_env, "up", "--base-port", str(base_port), "--set", "transport.acl=true",
               "--set", "planner.mode=static", timeout=180)     # (up waits up to 30 + 60 s itself)
    assert p.returncode == 0, (p.stdout, p.stderr)
    run_dir = Path(runs_env["WBMPC_RUNS"]) / "current"
    settings = json.loads((run_dir / "stack.json").read_text())
    assert settings["acl"] is True and settings["base_port"] == base_port
    assert Path(settings["credentials"]).parent == run_dir.resolve()

    # no flag repeated: the command reaches the planner with the run's credentials
    p = _wbmpc(runs_env, "cmd", "vel", "--vx", "0.2")
    assert p.returncode == 0, (p.stdout, p.stderr)
    r = _until(runs_env, lambda r: r["command"]["vx"] == 0.2 and (r["sim_time_s"] or 0) > 1.0, 40)
    assert r["services"] == {s: "RUNNING" for s in ("recorder", "planner", "interpolator", "motor_sim")}
    assert r["acl"] is True and r["diag_from"] == ["interpolator", "motor_sim", "planner", "recorder"]
    assert r["command"] == {"vx": 0.2, "vy": 0.0, "wz": 0.0, "height": CFG.commands.default_height}
    assert r["planner"]["cmd_received"] == 1 and r["planner"]["mode"] == "static"
    # (a loaded machine may starve the realtime loop into a fall even standing: either is reported)
    assert (r["fell_at_s"] is None) is (r["fell"] is False) and r["torso_height_m"] > 0, r
    assert r["episode"] == 1 and r["planner"]["rate_hz"] > 0 and r["realtime_factor"] > 0
    p = _wbmpc(runs_env, "status")
    assert p.returncode == 0 and re.search(r"fell: (yes|no)", p.stdout), p     # (it may fall meanwhile)
    assert "ACL on" in p.stdout and "command        vx +0.200" in p.stdout, p.stdout
    p = _wbmpc(runs_env, "status", "--json", "--watch", "--count", "2", "--period", "0.2")
    rows = [json.loads(line) for line in p.stdout.splitlines()]      # one JSON line per refresh
    assert p.returncode == 0 and len(rows) == 2 and rows[1]["sim_time_s"] > rows[0]["sim_time_s"], p

    # the Python Commander finds it too (the velocity script's path)
    monkeypatch.setenv("WBMPC_RUNS", runs_env["WBMPC_RUNS"])
    from services.commander import Commander
    with Commander(connect_timeout=10.0) as c:
        assert c.live and c.cfg.transport.acl and c.cfg.transport.base_port == base_port
        c.velocity(0.0)

    # a big push: the fall is seen, and logged once when it happened
    p = _wbmpc(runs_env, "cmd", "push", "--body", "base", "--force", "0", "300", "0", "--duration", "0.3")
    assert p.returncode == 0, (p.stdout, p.stderr)
    r = _until(runs_env, lambda r: r["fell"], 40)
    assert r["fell"] is True and r["fell_at_s"] > 0 and r["falls"] == 1, r
    fell_at, t_episode1 = r["fell_at_s"], r["sim_time_s"]
    log = (run_dir / "logs" / "motor_sim.log").read_text()
    assert log.count("fell at t =") == 1 and f"fell at t = {fell_at:.3f} s" in log and "WARNING" in log

    # reset: no process restarted, standing again at the origin, the new episode's counters
    pids = {s: Path(run_dir / "supervisord.pid").read_text() for s in ("sup",)}
    p = _wbmpc(runs_env, "reset")
    assert p.returncode == 0 and "episode 2 started" in p.stdout, (p.stdout, p.stderr)
    r = _until(runs_env, lambda r: r["episode"] == 2 and (r["sim_time_s"] or 0) > 0.5, 60)
    assert r["episode"] == 2 and r["sim_time_s"] > 0.5, r
    assert r["fell"] is False and r["fell_at_s"] is None and r["falls"] == 1, r
    assert r["torso_height_m"] > 0.55 and r["run_sim_time_s"] >= t_episode1 + r["sim_time_s"] - 0.5, r
    assert 0 < r["planner"]["episode_plans"] < r["planner"]["plans"], r
    assert r["services"] == {s: "RUNNING" for s in ("recorder", "planner", "interpolator", "motor_sim")}
    assert Path(run_dir / "supervisord.pid").read_text() == pids["sup"]
    for s in ("planner", "interpolator", "motor_sim"):      # started once each
        assert (run_dir / "logs" / f"{s}.log").read_text().count(f"{s} up") == 1, s
    assert "reset at t =" in (run_dir / "logs" / "motor_sim.log").read_text()

    # down: a run summary over the episodes
    p = _wbmpc(runs_env, "down", timeout=90)
    assert p.returncode == 0 and "episodes: 2, falls: " in p.stdout, (p.stdout, p.stderr)
    summary = json.loads((run_dir.resolve() / "summary.json").read_text())
    # (standing since: a loaded machine may have starved it into a second fall meanwhile)
    assert summary["episodes"] == 2 and summary["falls"] == 1 + summary["last_episode"]["fell"], summary
    p = _wbmpc(runs_env, "status")
    assert p.returncode == 3


def test_sigterm_to_wbmpc_run_takes_its_stack_down(tmp_path, runs_env, base_port, procs):
    """`wbmpc run` ended by SIGTERM (a process manager, `timeout`, a test's teardown) stops the
    supervised stack it started, as on Ctrl-C, and exits 143; before, SIGTERM ended it at once and
    left supervisord and the four services running."""
    log = tmp_path / "run.log"
    with open(log, "w") as out:
        p = procs.start([sys.executable, "-m", "wbmpc.cli", "run", "scenarios/walk_forward.yaml", "--mode",
                         "lockstep", "--transport", "zenoh", "--duration", "60", "--record", "off",
                         "--base-port", str(base_port)], stdout=out, stderr=subprocess.STDOUT, env=runs_env,
                        cwd=REPO_ROOT)
    pid_file = None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and p.poll() is None:     # the stack walks: progress lines
        files = list((tmp_path / "runs").glob("*/supervisord.pid"))
        if files and re.search(r"^  t = ", log.read_text(), re.M):
            pid_file = files[0]
            break
        time.sleep(0.5)
    assert pid_file is not None, log.read_text()[-2000:]
    sup = int(pid_file.read_text().strip())
    os.kill(sup, 0)                                  # running
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=90) == 143
    assert "stopping the stack" in log.read_text()
    gone = time.monotonic() + 30
    while time.monotonic() < gone and Path(f"/proc/{sup}").exists():
        time.sleep(0.2)
    assert not Path(f"/proc/{sup}").exists(), "supervisord still running after the run was terminated"
