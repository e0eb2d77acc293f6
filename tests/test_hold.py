"""Safe hold (services/interpolator/hold.py): the blend ramp, damping once fallen, and short
lockstep runs in which the plans stop (a killed or hung planner) and a restarted planner takes over."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.messages import State, VelocityCommand
from shared.robot.stance import nominal_qpos
from services.interpolator.core import Interpolator
from services.interpolator.hold import StanceHold, make_hold, smoothstep

MS = 1_000_000
CFG = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati", "lockstep.delay_s=0.02"),
                        mode="lockstep")


def _state(t_ns, fell=False):
    q = nominal_qpos(CFG.planner.stance)
    return State(seq=0, t_ns=t_ns, q=q, v=np.zeros(24), fell=fell)


def test_smoothstep_is_a_c1_ramp():
    assert smoothstep(-1) == 0.0 and smoothstep(0) == 0.0 and smoothstep(1) == 1.0 and smoothstep(2) == 1.0
    assert smoothstep(0.5) == pytest.approx(0.5)
    e = 1e-6
    assert (smoothstep(e) - smoothstep(0)) / e < 1e-5            # zero slope at both ends
    assert (smoothstep(1) - smoothstep(1 - e)) / e < 1e-5


def test_the_ramp_takes_hold_blend_s_in_and_resume_blend_s_out():
    h = StanceHold(CFG)
    ic = CFG.interpolator
    t = 0
    h.weight(True, t)
    for _ in range(int(ic.resume_blend_s * 1000) + 1):           # starts held: back onto the plans
        t += MS
        w = h.weight(True, t)
    assert w == 0.0
    ws = []
    for _ in range(int(ic.hold_blend_s * 1000)):
        t += MS
        ws.append(h.weight(False, t))
    assert 0.0 < ws[0] < 0.01 and ws[-1] == pytest.approx(1.0) and np.all(np.diff(ws) >= 0)
    assert h.entries == 1


def test_the_nominal_hold_is_the_static_balance_at_the_nominal_stance():
    h = StanceHold(CFG)
    q = nominal_qpos(CFG.planner.stance)
    np.testing.assert_allclose(h.nominal.q, q[7:], atol=1e-8)
    np.testing.assert_allclose(h.nominal.tau, h.balance.nominal.tau, atol=1e-6)


def test_damping_once_the_robot_fell_and_hold_before():
    ip = Interpolator(CFG.interpolator, CFG.motor_sim.kp, CFG.motor_sim.kd, hold=make_hold(CFG))
    s = ip.held(None, _state(0))
    assert ip.mode == "hold" and s.fallback and s.plan_seq == -1
    assert np.all(s.kp == CFG.motor_sim.kp) and np.abs(s.tau_ff).max() > 1.0
    s = ip.held(None, _state(MS, fell=True))
    assert ip.mode == "damping" and s.fallback and np.all(s.kp == 0) and np.all(s.tau_ff == 0)
    assert ip.hold_ticks == 1 and ip.fallback_ticks == 1


def test_the_step_holds_when_plans_stop_and_the_diag_says_so():
    from services.interpolator.step import InterpolatorStep
    step = InterpolatorStep(dataclasses.replace(CFG, mode="realtime"))
    st = step.take_states([_state(0)])
    sp = step.setpoint(st)
    f = step.figures()
    assert sp.fallback and f["mode"] == "hold" and f["hold_ticks"] == 1 and f["fallback_ticks"] == 0


def _run(vx, outage, duration, sets=(), restart_cmd=None, hangs=False):
    from wbmpc.harness import run_inproc
    cfg = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati",
                                  "lockstep.delay_s=0.02") + sets, mode="lockstep")
    ev = [(0.0, VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=0.0, wz=0.0, height=0.65))]
    if restart_cmd is not None:
        t, v = restart_cmd
        ev.append((t, VelocityCommand(seq=1, t_ns=0, t_apply_ns=int(t * 1e9), vx=v, vy=0.0, wz=0.0, height=0.65)))
    return run_inproc(cfg, tuple(ev), duration, planner_outage=outage, planner_hangs=hangs)


def _dtau(trace):
    return np.abs(np.diff(np.array(trace.sp_tau), axis=0)).max(axis=1)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_standing_robot_stays_up_3_s_after_the_plans_stop_with_continuous_torque():
    tr = _run(0.0, (1.0, None), 4.0)
    _, q, _ = tr.arrays()
    assert not tr.fell and q[-1, 2] > 0.62
    assert tr.sp_mode[-1] == "hold" and tr.hold_ticks > 2500
    assert _dtau(tr)[900:].max() < 1.0                 # N m per 1 ms tick, through the switch


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_without_the_hold_the_standing_robot_falls_when_the_plans_stop():
    tr = _run(0.0, (1.0, None), 3.0, sets=("interpolator.hold=false",))
    assert tr.fell


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_walking_robot_stops_holds_and_walks_again_after_the_planner_restarts():
    tr = _run(0.4, (1.3, 2.3), 4.5, restart_cmd=(2.8, 0.3))
    t, q, _ = tr.arrays()
    assert not tr.fell
    modes = tr.sp_mode
    assert "hold" in modes[1300:2300] and modes[-1] == "plan"
    i_hold, i_cmd = 2200, 2800
    assert abs(q[i_hold, 0] - q[1900, 0]) < 0.05      # stopped while held
    assert q[-1, 0] - q[i_cmd, 0] > 0.2                 # walking again on command
    d = _dtau(tr)
    assert d[1250:2500].max() <= d[200:1250].max()      # no torque step larger than walking's own


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_walking_robot_rides_out_a_planner_stall_longer_than_hold_after_and_walks_on():
    # a realtime planner starved of CPU for 90 ms (hold_after_s is 60 ms): the blend into the hold
    # begins, the same planner's plans come back and take over again
    tr = _run(0.4, (1.15, 1.24), 3.0, hangs=True)
    t, q, _ = tr.arrays()
    assert not tr.fell
    modes = tr.sp_mode
    assert {"blend", "hold"} & set(modes[1200:1400]) and set(modes[1600:]) == {"plan"}
    assert q[-1, 0] - q[1500, 0] > 0.4                 # still walking at ~0.4 m/s
    assert _dtau(tr)[1100:1600].max() <= 1.5 * _dtau(tr)[200:1100].max()   # (plan switches: ~13 N m)


def test_a_blend_longer_than_the_plans_is_a_config_error():
    from shared.errors import ConfigError
    cfg = load_stack_config(sets=("interpolator.hold_blend_s=0.9",))
    with pytest.raises(ConfigError, match="horizon"):
        StanceHold(cfg)


def test_a_late_tick_across_the_staleness_instant_credits_only_the_stale_time():
    """A starved interpolator skips states: its first tick after the plan went stale comes late,
    and only the part after hold_after_s counts towards the blend (the hold is never early)."""
    h = StanceHold(CFG)
    ic = CFG.interpolator
    t_start = 0
    stale = t_start + h.after_ns
    t = 0
    for _ in range(int(ic.resume_blend_s * 1000) + 2):           # onto the plans
        h.weight(True, t)
        t += MS
    t = stale - 20 * MS                                          # last fresh tick, 20 ms before staleness
    assert h.weight(True, t) == 0.0
    t = stale + 2 * MS                                           # the next tick comes 22 ms later
    assert h.weight(False, t, stale) == pytest.approx(smoothstep(2 * MS * 1e-9 / ic.hold_blend_s))
    t_full = None
    while t_full is None:
        t += MS
        if h.weight(False, t, stale) >= 1.0:
            t_full = t
    assert t_full == pytest.approx(stale + ic.hold_blend_s * 1e9, abs=MS)
    assert t_full >= stale + ic.hold_blend_s * 1e9 - 1


def test_after_a_stale_plan_only_a_planner_back_at_its_rate_ends_the_hold():
    """Plans every 100 ms (slower than 1 / hold_after_s) go stale one after the other: none is
    followed again; plans every 10 ms are, from the RESUME_AFTER_PLANS-th one in a row."""
    from services.interpolator.hold import RESUME_AFTER_PLANS
    h = StanceHold(CFG)
    assert h.fresh(0, 0) and h.fresh(0, h.after_ns)               # the first plan, until it is stale
    assert not h.fresh(0, h.after_ns + MS) and h.probation
    slow = [k * 100 * MS for k in range(1, 6)]
    assert not any(h.fresh(t, t) for t in slow)                    # new but slow plans: still held
    t = slow[-1]
    fresh = []
    for _ in range(RESUME_AFTER_PLANS + 1):
        t += 10 * MS
        fresh.append(h.fresh(t, t))
    assert fresh == [False] * (RESUME_AFTER_PLANS - 1) + [True, True] and not h.probation


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_10_hz_planner_blends_the_walking_robot_into_the_stance_instead_of_falling():
    # (before the cadence rule: followed plan by plan, it fell at 2.6 s)
    tr = _run(0.3, None, 3.2, sets=("planner.rate_hz=10", "lockstep.delay_s=0.01"))
    t, q, _ = tr.arrays()
    assert not tr.fell and q[-1, 2] > 0.62
    assert set(tr.sp_mode[-1000:]) == {"hold"}
    assert abs(q[-1, 0] - q[-1000, 0]) < 0.05                         # standing still, held


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_walk_the_stance_cannot_brake_is_caught_by_a_capture_step():
    """0.4 m/s, the planner dead from 2.0 s (the one kill time of twelve over two gait cycles that
    the stance alone does not stop: its capture point stays outside the feet): with the capture
    step the robot stops and stands; without it (hold_step false) it falls."""
    tr = _run(0.4, (2.0, 6.0), 3.8)
    _, q, _ = tr.arrays()
    assert not tr.fell and tr.hold_steps == 1
    assert abs(q[-1, 0] - q[-300, 0]) < 0.01                  # standing still at the end
    tr = _run(0.4, (2.0, 6.0), 3.8, sets=("interpolator.hold_step=false",))
    assert tr.fell and tr.hold_steps == 0
