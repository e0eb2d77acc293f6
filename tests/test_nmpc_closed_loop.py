"""NMPC closed loop (in process, lockstep, delay = one planner period, paper PD gains, no model randomisation).

Each scenario runs the whole stack's cores for its full duration and checks the issue's criteria,
with each QP backend: OSQP on the paper's form and Riccati-ADMM on the stagewise form (20 ADMM
iterations, the default).
"""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from services.commander.profiles import load_scenario
from wbmpc.run import run_scenario

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]
BACKENDS = pytest.mark.parametrize("qp", ["osqp", "riccati"])


def _cfg(qp):
    cfg = load_stack_config(sets=("planner.mode=nmpc", f"planner.nmpc.qp_backend={qp}"), mode="lockstep")
    period = 1.0 / cfg.planner.rate_hz
    return dataclasses.replace(cfg, lockstep=dataclasses.replace(cfg.lockstep, delay_s=period))


def _run(tmp_path, scenario, qp):
    cfg = _cfg(qp)
    scen = load_scenario(scenario, cfg.commands, cfg.motor_sim.push_bodies)
    summary, trace = run_scenario(cfg, scen.events, scen.duration_s, "inproc", tmp_path, None, None)
    assert summary["planner"]["backend"] == qp
    print(scenario, qp, {k: summary[k] for k in ("fell", "torso_height_m", "base_velocity")},
          "planner total median", round(summary["planner"]["total_ms"]["median"], 2), "ms")
    return scen, summary, trace


def _mean_last(trace, seconds, index):
    from wbmpc.summary import heading_velocities
    t, q, v = trace.arrays()
    sel = t >= t[-1] - int(seconds * 1e9)
    return float(heading_velocities(q[sel], v[sel])[:, index].mean())


@BACKENDS
def test_walk_forward_half_a_metre_per_second(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/walk_forward.yaml", qp)
    assert scen.duration_s >= 6.0
    assert not s["fell"]
    assert 0.4 <= _mean_last(trace, 3.0, 0) <= 0.6


@BACKENDS
def test_walk_lateral(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/walk_lateral.yaml", qp)
    assert not s["fell"]
    vy = _mean_last(trace, 3.0, 1)
    assert abs(vy - 0.3) <= 0.25 * 0.3, vy


@BACKENDS
def test_turn(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/turn.yaml", qp)
    assert not s["fell"]
    wz = _mean_last(trace, 3.0, 2)
    assert abs(wz - 1.0) <= 0.25 * 1.0, wz


@BACKENDS
def test_stand_then_lateral_push(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/stand_push.yaml", qp)
    assert any(ev.KIND == "cmd_push" and abs(ev.force[1]) >= 40 for _, ev in scen.events)
    assert not s["fell"]


STOP_AFTER_LATERAL = """
name: lateral_stop
description: "standing, 2 s of lateral walking at 0.3 m/s, then a stop and 5 s of standing"
duration_s: 8.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 1.0
    velocity: {vx: 0.0, vy: 0.3, wz: 0.0}
  - at: 3.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
"""


def _foot_offsets(qpos):
    """(right heel, right toe) distances [m] from the line through the left heel and toe contact
    points (positive: to its right, where the feet belong; the simple collision model asks the
    right heel and toe to keep >= foot_distance_min from the left foot's frame plane)."""
    from shared.robot.stance import contact_positions
    lt, lh, rt, rh = contact_positions(qpos)
    ax = (lt - lh)[:2] / np.linalg.norm((lt - lh)[:2])
    right = np.array([ax[1], -ax[0]])
    return float(np.dot(rh[:2] - lh[:2], right)), float(np.dot(rt[:2] - lt[:2], right))


@pytest.mark.parametrize("rate_hz", [100.0, 50.0])
def test_a_stopped_lateral_walk_stands_still_with_the_feet_apart(tmp_path, rate_hz):
    """A lateral walk stopped by a zero command: the robot steps until it has slowed down, then
    stands with the feet apart and still (no creep), also at half the planner rate (as a slow
    machine runs it in real time). Before: the trailing foot braked the walk alone and crossed the
    left foot's plane; standing after it, plans with the nominal stance's torques squeezed the feet
    together (creep of ~6 mm/s) and, at 50 Hz, the plans diverged until the robot fell."""
    path = tmp_path / "lateral_stop.yaml"
    path.write_text(STOP_AFTER_LATERAL)
    cfg = _cfg("riccati")
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, rate_hz=rate_hz))
    scen = load_scenario(path, cfg.commands, cfg.motor_sim.push_bodies)
    summary, trace = run_scenario(cfg, scen.events, scen.duration_s, "inproc", tmp_path, None, None)
    assert not summary["fell"]
    t, q, v = trace.arrays()
    late = t >= int(5.0e9)
    first, last = np.flatnonzero(late)[[0, -1]]
    from shared.robot.stance import contact_positions
    moved = np.abs(contact_positions(q[last]) - contact_positions(q[first])).max()
    assert moved <= 0.002, f"the feet moved {moved * 1e3:.1f} mm in 3 s of standing"
    d_min = cfg.planner.nmpc.foot_distance_min
    assert min(_foot_offsets(q[last])) >= d_min - 0.01, _foot_offsets(q[last])
    assert np.abs(v[late][:, :2]).max() <= 0.05


@pytest.mark.parametrize("direction", [0.0, 180.0])
def test_standing_pushed_forward_or_backward_steps_and_stands_again(direction):
    """60 N on the base for 0.1 s, forwards or backwards, while standing (the two directions that
    fell while the planner kept both feet planted): the capture point nears the edge of the feet,
    the robot steps in place, stays up, and is standing still, feet down, 2.5 s after the push."""
    from shared.messages import Push, VelocityCommand
    from wbmpc.harness import run_inproc
    cfg = _cfg("riccati")
    a = np.radians(direction)
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0, height=cfg.commands.default_height)
    push = Push(seq=1, t_ns=0, t_apply_ns=1_000_000_000, body="base", force=np.array([60 * np.cos(a), 60 * np.sin(a), 0.0]),
                torque=np.zeros(3), duration_s=0.1)
    got = {}
    trace = run_inproc(cfg, ((0.0, cmd), (1.0, push)), 4.0, on_planner=lambda p: got.setdefault("planner", p))
    nmpc = got["planner"]
    while not hasattr(nmpc, "gait"):                 # (the predictive wrapper around the NMPC)
        nmpc = nmpc.planner
    assert not trace.fell
    assert nmpc.stats["push_steps"] == 1
    assert not nmpc.gait.walking
    t, q, v = trace.arrays()
    late = t >= int(3.5e9)
    assert np.abs(v[late][:, :2]).max() <= 0.05
    from shared.robot.stance import contact_positions
    assert np.abs(contact_positions(q[-1])[:, 2]).max() <= 0.005


@pytest.mark.parametrize("ramp", [True, False])
def test_the_command_ramp_takes_the_arm_swing_and_the_violation_out_of_a_walks_start(ramp):
    """A 0.5 m/s command from standing: stepped into the references, the first plans swing the arms
    (the whole change of momentum asked for at once) and their violation jumps; ramped at 1 m/s^2
    (``planner.nmpc.command_accel``) neither happens, and the walk is as fast after a second."""
    from shared.messages import Plan, VelocityCommand
    from shared.robot.layout import JOINT_NAMES
    from wbmpc.harness import run_inproc
    sets = () if ramp else ("planner.nmpc.command_accel=0", "planner.nmpc.command_yaw_accel=0")
    cfg = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati") + sets,
                            mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.5, vy=0.0, wz=0.0, height=0.65)
    plans = []
    trace = run_inproc(cfg, ((0.0, cmd),), 2.0, wire=False,
                       on_message=lambda m: plans.append(m) if isinstance(m, Plan) else None)
    t, q, v = trace.arrays()
    arms = [6 + j for j, name in enumerate(JOINT_NAMES) if "shoulder" in name or "elbow" in name]
    first = t < 1_000_000_000
    arm_speed = np.abs(v[first][:, arms]).max()
    violation = max(p.residuals["violation"] for p in plans if p.t_ns < 1_000_000_000)
    assert not trace.fell
    assert _mean_last(trace, 0.6, 0) > 0.4                # walking at about the command by 1.4-2 s
    if ramp:
        assert arm_speed < 6.0 and violation < 600.0
    else:
        assert arm_speed > 12.0 and violation > 800.0
