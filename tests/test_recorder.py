"""Recorder: writer core into a real .rrd, the service process over real Zenoh, the bounded queue.

The messages are real: states from a short MuJoCo simulation of the model holding its pose, a
plan built with numpy that passes ``Plan.check``, setpoints, a velocity command, a push and a
diag. Recordings are read back with ``rerun.chunk.RrdReader`` (rerun 0.41 has no
``rerun.dataframe``).
"""
from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import rerun.chunk as rrc
import rerun_cli

from services.recorder.core import MessageQueue, Recorder
from services.recorder.writer import RecordingWriter, open_recording
from shared.config import RecordLevel, load_stack_config
from shared.messages import Diag, Plan, Push, Setpoint, State, VelocityCommand
from shared.robot import MODEL_PATH
from shared.robot.conventions import mujoco_to_planner
from shared.robot.layout import CONTACTS, FEET, JOINT_NAMES, NC, NJ, TOTAL_MASS

REPO = Path(__file__).resolve().parent.parent
CFG = load_stack_config()
N_STATES = 200
STATE_KEYS = ("base_height", "base_vx", "base_vy", "base_wz", "fell")


# ----------------------------------------------------------------------------- messages
def standing_states(n: int = N_STATES, t0_ns: int = 1_000_000_000) -> list[State]:
    """n states at 1 kHz from MuJoCo: the model at its reference pose, PD holding its angles."""
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)                 # qpos0: body positions of the model file
    d.ctrl[:] = d.qpos[7:]                    # PD targets = current joint angles
    sub = int(round(1e-3 / m.opt.timestep))
    out = []
    for i in range(n):
        mujoco.mj_step(m, d, nstep=sub)
        q = d.qpos.copy()
        q[3:7] /= np.linalg.norm(q[3:7])
        out.append(State(seq=i, t_ns=t0_ns + (i + 1) * 1_000_000, q=q, v=d.qvel.copy(),
                         fell=bool(q[2] < 0.35)))
    return out


def make_plan(state: State, seq: int = 0, k: int = 33, dt: float = 0.025) -> Plan:
    qp, vp = mujoco_to_planner(state.q, state.v)
    knots = np.arange(k) * dt
    q = np.tile(qp, (k, 1))
    q[:, 0] += 0.2 * knots                    # drifting forward at 0.2 m/s
    v = np.tile(np.zeros_like(vp), (k, 1))
    forces = np.zeros((k - 1, NC, 3))
    forces[:, :, 2] = TOTAL_MASS * 9.81 / NC
    plan = Plan(seq=seq, t_ns=state.t_ns, mode="static", backend="osqp", knots_s=knots, q=q, v=v,
                tau=np.zeros((k - 1, NJ)), forces=forces, contact=np.ones((k - 1, NC)),
                timing_ms={"qp_data": 1.5, "qp_step": 2.0, "total": 4.0},
                residuals={"primal": 1e-6, "dual": 2e-6}, margins={"friction": 0.3})
    plan.check()
    return plan


def make_setpoint(state: State, seq: int) -> Setpoint:
    return Setpoint(seq=seq, t_ns=state.t_ns, plan_seq=0, fallback=False, q_des=state.q[7:].copy(),
                    qd_des=np.zeros(NJ), tau_ff=np.full(NJ, 0.5), kp=np.full(NJ, 50.0),
                    kd=np.full(NJ, 2.0))


def message_set() -> dict:
    states = standing_states()
    mid = states[N_STATES // 2]
    return {
        "states": states,
        "setpoints": [make_setpoint(s, i) for i, s in enumerate(states)],
        "plans": [make_plan(states[i], seq=j) for j, i in enumerate(range(0, N_STATES, 50))],
        "velocity": VelocityCommand(seq=0, t_ns=mid.t_ns, t_apply_ns=mid.t_ns, vx=0.3, vy=0.0,
                                    wz=0.1, height=0.6),
        "push": Push(seq=0, t_ns=mid.t_ns, t_apply_ns=mid.t_ns, body="base",
                     force=np.array([40.0, 0.0, 0.0]), torque=np.zeros(3), duration_s=0.05),
        "diag": Diag(seq=0, t_ns=mid.t_ns, service="motor_sim",
                     values={"steps": 123, "rt_factor": 0.98, "lockstep": False, "note": "x"}),
    }


def ordered(msgs: dict) -> list:
    """Messages in the order a running stack would publish them."""
    plans = {p.t_ns: p for p in msgs["plans"]}
    out = []
    for s, sp in zip(msgs["states"], msgs["setpoints"]):
        out.append(s)
        if s.t_ns in plans:
            out.append(plans[s.t_ns])
        out.append(sp)
        if s.t_ns == msgs["velocity"].t_ns:
            out += [msgs["velocity"], msgs["push"], msgs["diag"]]
    return out


# ----------------------------------------------------------------------------- reading back
def read_rrd(path: Path) -> dict[str, dict]:
    """entity path -> {"static": bool, "t": sorted sim_time [ns], "batches": [record batches]}."""
    store = rrc.RrdReader(path).stream().collect()
    out: dict[str, dict] = {}
    for ch in store.stream():
        e = out.setdefault(ch.entity_path, {"static": False, "t": [], "batches": []})
        rb = ch.to_record_batch()
        e["batches"].append(rb)
        if ch.is_static:
            e["static"] = True
        if "sim_time" in rb.schema.names:
            e["t"] += rb.column("sim_time").cast("int64").to_pylist()
    for e in out.values():
        e["t"].sort()
    return out


def column(entity: dict, name: str) -> list:
    """Values of component column ``name`` (e.g. 'Transform3D:translation') in sim_time order."""
    rows = []
    for rb in entity["batches"]:
        if name in rb.schema.names and "sim_time" in rb.schema.names:
            rows += zip(rb.column("sim_time").cast("int64").to_pylist(), rb.column(name).to_pylist())
    return [v for _, v in sorted(rows, key=lambda r: r[0])]


def expected_entities() -> set[str]:
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    bodies = {m.body(i).name for i in range(1, m.nbody)}
    out = {f"/robot/{b}" for b in bodies}
    out |= {f"/robot/{m.body(int(m.geom_bodyid[g])).name}/{g}" for g in range(m.ngeom)
            if m.geom_bodyid[g] != 0}
    out |= {f"/robot/{n}/trajectory" for n in ("torso",) + FEET}
    out |= {f"/state/{k}" for k in STATE_KEYS}
    out |= {"/plan/torso", "/plan/feet", "/plan/forces", "/plan/timing", "/plan/margins", "/plan/residuals"}
    out |= {"/setpoint/q_des", "/setpoint/tau_ff", "/setpoint/fallback", "/cmd/push", "/cmd/push/log"}
    out |= {f"/cmd/velocity/{k}" for k in ("vx", "vy", "wz", "height")}
    out |= {"/diag/motor_sim"}
    return out


def kept(items: list, every: int, last: bool = False) -> list:
    """The items a counter keeping one in ``every`` keeps (+ the last one if ``last``)."""
    out = items[::every]
    return out + [items[-1]] if last and out[-1] is not items[-1] else out


def series_names(ents: dict, path: str) -> list[str]:
    return [n for rb in ents[path]["batches"] if "SeriesLines:names" in rb.schema.names
            for n in rb.column("SeriesLines:names").to_pylist()[0]]


def check_recording(ents: dict, msgs: dict, level: RecordLevel) -> None:
    missing = expected_entities() - set(ents)
    assert not missing, f"missing entities: {sorted(missing)}"
    states = kept(msgs["states"], level.state_every, last=True)   # the newest state is always logged
    for k in STATE_KEYS:
        t = ents[f"/state/{k}"]["t"]
        assert t == [s.t_ns for s in states], k
    heights = column(ents["/state/base_height"], "Scalars:scalars")
    np.testing.assert_allclose([h[0] for h in heights], [s.q[2] for s in states])
    sps = kept(msgs["setpoints"], level.setpoint_every)
    assert ents["/setpoint/q_des"]["t"] == [sp.t_ns for sp in sps]
    assert series_names(ents, "/setpoint/q_des") == list(JOINT_NAMES)       # one series per joint
    np.testing.assert_allclose(column(ents["/setpoint/tau_ff"], "Scalars:scalars"),
                               [sp.tau_ff for sp in sps])
    plans = kept(msgs["plans"], level.plan_every)
    assert ents["/plan/torso"]["t"] == [p.t_ns for p in plans]
    assert series_names(ents, "/plan/timing") == list(plans[0].timing_ms)
    np.testing.assert_allclose(column(ents["/plan/timing"], "Scalars:scalars")[0],
                               list(plans[0].timing_ms.values()))
    diag = msgs["diag"].values                                         # strings are not plotted
    assert series_names(ents, "/diag/motor_sim") == [k for k, v in diag.items() if not isinstance(v, str)]
    # the command is logged when it applies, then held (re-logged) up to the last state
    t_cmd = ents["/cmd/velocity/vx"]["t"]
    assert t_cmd[0] == msgs["velocity"].t_apply_ns and t_cmd[-1] == states[-1].t_ns, t_cmd
    assert column(ents["/cmd/velocity/vx"], "Scalars:scalars") == [[msgs["velocity"].vx]] * len(t_cmd)
    assert ents["/cmd/push/log"]["t"] == [msgs["push"].t_apply_ns]
    for name in ("torso",) + FEET:                         # the strips were logged over time
        strips = column(ents[f"/robot/{name}/trajectory"], "LineStrips3D:strips")
        assert strips and len(strips[-1][0]) >= 2, name
    # the geoms are static, the body poses are not
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    for g in range(m.ngeom):
        if m.geom_bodyid[g]:
            assert ents[f"/robot/{m.body(int(m.geom_bodyid[g])).name}/{g}"]["static"]
    # the last base pose is the last state's: translation = qpos[:3], quaternion xyzw = qpos[4:7], qpos[3]
    last = states[-1].q
    assert ents["/robot/base"]["t"][-1] == states[-1].t_ns
    tr = column(ents["/robot/base"], "Transform3D:translation")[-1]
    quat = column(ents["/robot/base"], "Transform3D:quaternion")[-1]
    np.testing.assert_allclose(np.ravel(tr), last[:3], atol=1e-6)
    np.testing.assert_allclose(np.ravel(quat), last[[4, 5, 6, 3]], atol=1e-6)


# ----------------------------------------------------------------------------- (1) core
@pytest.mark.parametrize("level", ["full", "light"])
def test_writer_records_every_entity_at_its_level_and_ends_at_the_last_state(tmp_path, level):
    msgs = message_set()
    path = tmp_path / "core.rrd"
    lv = getattr(CFG.recorder, level)
    writer = RecordingWriter(open_recording(rrd=path), CFG.recorder, level=lv)
    kept_now = [writer.write(msg) for msg in ordered(msgs)]
    writer.close()
    n_kept = (len(kept(msgs["states"], lv.state_every)) + len(kept(msgs["setpoints"], lv.setpoint_every))
              + len(kept(msgs["plans"], lv.plan_every)) + 3)           # + velocity, push, diag
    assert sum(kept_now) == n_kept
    last_extra = (len(msgs["states"]) - 1) % lv.state_every != 0       # the skipped newest state, at close
    assert writer.logged == n_kept + last_extra
    ents = read_rrd(path)
    check_recording(ents, msgs, lv)
    # the plan's knot-0 contact points are the state's contact sites (planner -> MuJoCo round trip)
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    plan = kept(msgs["plans"], lv.plan_every)[-1]
    d.qpos[:] = next(s.q for s in msgs["states"] if s.t_ns == plan.t_ns)
    mujoco.mj_kinematics(m, d)
    sites = d.site_xpos[[m.site(c).id for c in CONTACTS]]
    feet = np.array(column(ents["/plan/feet"], "Points3D:positions")[-1])
    assert feet.shape == (plan.knots_s.shape[0] * NC, 3)
    np.testing.assert_allclose(feet[:NC], sites, atol=1e-5)
    # the file was closed properly: it has its footer (the indexed reader needs it)
    assert len(rrc.RrdReader(path).store()) > 0


# ----------------------------------------------------------------------------- (2) process
def _start_recorder(procs, base_port: int, log: Path, *out: str) -> subprocess.Popen:
    """``python -m services.recorder <out...> --base-port P --set recorder.level=full``, output to
    ``log`` (conftest's procs fixture stops it by PID at teardown)."""
    with open(log, "wb") as f:
        return procs.start([sys.executable, "-m", "services.recorder", *out,
                            "--base-port", str(base_port), "--set", "recorder.level=full"], cwd=REPO,
                           stdout=f, stderr=subprocess.STDOUT)


def _publish(base_port: int, msgs: dict, bad: int = 0):
    """Publish ``msgs`` from a tool node once the recorder is alive; returns the node and the
    inbox of the recorder's diag."""
    from shared.transport import Node
    node = Node(dataclasses.replace(CFG.transport, base_port=base_port), None)
    try:
        t = node.topics
        assert not node.wait_alive({"recorder"}, 10), "recorder not alive"
        diag = node.inbox(t.diag("recorder"), Diag.decode)
        keys = {State: t.state, Setpoint: t.setpoint, Plan: t.plan, VelocityCommand: t.cmd_velocity,
                Push: t.cmd_push, Diag: t.diag("motor_sim")}
        for key in keys.values():
            assert node.wait_matching(key, 10), key
        for msg in ordered(msgs):
            node.put(keys[type(msg)], msg)
        for _ in range(bad):
            node.put_raw(t.state, b"\x81\xa1vx")       # truncated msgpack: a bad message
    except BaseException:
        node.close()
        raise
    return node, diag


def _wait_logged(diag, msgs: dict, bad: int = 0, timeout: float = 20.0) -> Diag:
    full = CFG.recorder.full                                  # the processes here record at full
    want = {"logged_state": len(msgs["states"]),
            "logged_setpoint": len(kept(msgs["setpoints"], full.setpoint_every)),
            "received_setpoint": len(msgs["setpoints"]),
            "logged_plan": len(msgs["plans"]), "logged_cmd_velocity": 1, "logged_cmd_push": 1,
            "bad_dropped": bad}
    last = diag.wait_for(lambda d: all(d.values.get(k) == v for k, v in want.items()), timeout)
    assert last is not None, f"recorder did not log everything in {timeout} s"
    return last


def test_recorder_process_records_published_messages_and_exits_cleanly_on_sigterm(tmp_path, procs,
                                                                                 base_port):
    msgs = message_set()
    base = base_port
    rrd = tmp_path / "x.rrd"
    proc = _start_recorder(procs, base, tmp_path / "recorder.log", "--rrd", str(rrd))
    node, diag = _publish(base, msgs, bad=3)
    try:
        d = _wait_logged(diag, msgs, bad=3)
        assert d.values["dropped_queue"] == 0
        assert d.values["write_errors"] == 0
    finally:
        node.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, (tmp_path / "recorder.log").read_text()
    ents = read_rrd(rrd)
    check_recording(ents, msgs, CFG.recorder.full)
    assert "received" in series_names(ents, "/diag/recorder")   # its own diag, logged
    assert len(rrc.RrdReader(rrd).store()) > 0                  # footer written: closed properly


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_recorder_killed_with_sigkill_leaves_the_flushed_data_readable(tmp_path, procs, base_port):
    msgs = message_set()
    base = base_port
    rrd = tmp_path / "killed.rrd"
    proc = _start_recorder(procs, base, tmp_path / "recorder.log", "--rrd", str(rrd),
                           "--set", "recorder.full.flush_s=0.5")
    node, diag = _publish(base, msgs)
    try:
        _wait_logged(diag, msgs)
        time.sleep(1.5)                    # > the recorder's flush period (0.5 s, also Rerun's batching tick)
    finally:
        node.close()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    ents = read_rrd(rrd)                   # no footer, but the chunks written so far are readable
    t = ents["/state/base_height"]["t"]
    assert (t[0], t[-1], len(t)) == (msgs["states"][0].t_ns, msgs["states"][-1].t_ns, N_STATES)
    assert "/plan/feet" in ents and "/robot/base" in ents


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_recorder_streams_to_a_live_viewer_with_connect(tmp_path, procs, base_port):
    """--connect: a headless Rerun server on 127.0.0.1 (the CLI's --save mode) receives the stream.

    The native CLI binary is started directly (the ``rerun`` script is a Python wrapper that runs
    it as a child, so signalling the wrapper would leave the server running)."""
    msgs = message_set()
    base, port = base_port, base_port + 9      # (conftest: ten free ports from base_port)
    got = tmp_path / "received.rrd"
    env = dict(os.environ, CI="1")           # rerun's usage analytics stay off on CI
    with open(tmp_path / "viewer.log", "wb") as f:
        viewer = procs.start([str(Path(rerun_cli.__file__).with_name("rerun")), "--bind", "127.0.0.1",
                              "--port", str(port), "--save", str(got)],
                             stdout=f, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 15
    while True:                              # wait for the server to listen
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            break
        except OSError:
            assert time.monotonic() < deadline, (tmp_path / "viewer.log").read_text()
            time.sleep(0.1)
    proc = _start_recorder(procs, base, tmp_path / "recorder.log",
                           "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
    node, diag = _publish(base, msgs)
    try:
        _wait_logged(diag, msgs)
    finally:
        node.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, (tmp_path / "recorder.log").read_text()
    viewer.send_signal(signal.SIGINT)
    try:
        viewer.wait(15)
    except subprocess.TimeoutExpired:        # its Ctrl-C handling can hang; the file is written as
        viewer.kill()                        # the stream comes (a missing footer is read all the same)
        viewer.wait(15)
    ents = read_rrd(got)
    t = ents["/state/base_height"]["t"]
    assert (t[0], t[-1], len(t)) == (msgs["states"][0].t_ns, msgs["states"][-1].t_ns, N_STATES)
    assert not expected_entities() - set(ents)


# ----------------------------------------------------------------------------- (3) queue
def test_queue_drops_and_counts_when_full_and_the_callback_never_blocks(tmp_path):
    size, n = 1000, 100_000
    q = MessageQueue(size)
    data = standing_states(1)[0].encode()
    worst = 0.0
    t_all = time.perf_counter()
    for i in range(n):
        t = time.perf_counter()
        q.push("wbmpc/humanoid/state", data)
        worst = max(worst, time.perf_counter() - t)
    t_all = time.perf_counter() - t_all
    assert (q.received, q.dropped, len(q)) == (n, n - size, size)
    assert t_all / n < 20e-6, f"{t_all / n * 1e6:.1f} us per call"
    assert worst < 0.05, f"slowest call {worst * 1e3:.1f} ms"
    assert [k for k, _ in q.pop_many(3)] == ["wbmpc/humanoid/state"] * 3   # oldest kept, FIFO

    # the same through the recorder's Zenoh callback with its writer thread not running
    writer = RecordingWriter(open_recording(rrd=tmp_path / "q.rrd"), CFG.recorder, level=CFG.recorder.full)
    rec = Recorder(writer, size)             # nothing steps it: nothing consumes
    t_all = time.perf_counter()
    for i in range(n):
        rec.on_sample("wbmpc/humanoid/state", data)
    t_all = time.perf_counter() - t_all
    c = rec.counters()
    assert (c["received"], c["dropped_queue"], c["queue_len"]) == (n, n - size, size)
    assert t_all / n < 20e-6
    writer.close()


def test_recorder_level_off_writes_nothing_and_still_reports(tmp_path, procs, base_port):
    from shared.transport import Node
    rrd = tmp_path / "off.rrd"
    with open(tmp_path / "recorder.log", "wb") as f:
        proc = procs.start([sys.executable, "-m", "services.recorder", "--rrd", str(rrd), "--base-port",
                            str(base_port), "--set", "recorder.level=off"], cwd=REPO, stdout=f,
                           stderr=subprocess.STDOUT)
    node = Node(dataclasses.replace(CFG.transport, base_port=base_port), None)
    try:
        assert not node.wait_alive({"recorder"}, 10), "recorder not alive"
        diag = node.inbox(node.topics.diag("recorder"), Diag.decode)
        d = diag.wait_for(lambda d: True, 10)
        assert d is not None and d.values["level"] == "off" and "received" not in d.values
        assert not node.wait_matching(node.topics.state, 1.0)     # it subscribes to nothing
    finally:
        node.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, (tmp_path / "recorder.log").read_text()
    assert not rrd.exists()
