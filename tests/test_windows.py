"""Realtime setpoint windows (Setpoint.ahead): the interpolator's window is what it would send tick by
tick from the same state, computing it changes nothing the next window computes again, and motor_sim
steps every tick with the window's setpoint for it. Plus the CPU placement split."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.errors import ConfigError
from shared.messages import Plan, Setpoint, State
from shared.placement import Placement, split
from shared.robot.layout import NJ, NV
from shared.robot.stance import nominal_qpos
from services.interpolator.step import InterpolatorStep
from services.motor_sim.step import MotorSimStep

MS = 1_000_000
W = 10


def _cfg(*sets):
    return load_stack_config(sets=sets, mode="realtime")


def _plan(seq, t0_ns, seed=0, n=33, dt=0.025):
    rng = np.random.default_rng(seed)
    knots = np.arange(n) * dt
    return Plan(seq=seq, t_ns=t0_ns, mode="nmpc", backend="riccati", knots_s=knots,
                q=rng.normal(scale=0.1, size=(n, NV)), v=rng.normal(size=(n, NV)),
                tau=rng.normal(size=(2, NJ)), forces=np.zeros((n - 1, 4, 3)), contact=np.ones((n - 1, 4)),
                timing_ms={}, residuals={}, margins={})


def _state(cfg, t_ns):
    return State(seq=0, t_ns=t_ns, q=nominal_qpos(cfg.planner.stance), v=np.zeros(NV), fell=False)


def _rows(sp):
    return [sp.at(sp.t_ns + j * MS) for j in range(sp.ticks)]


def _tick_by_tick(cfg, plans_at, t_ns):
    """A step fed the same plans, serving one state per tick up to t_ns, then the W ticks from it
    with the same state (what a window from the state at t_ns stands for)."""
    step = InterpolatorStep(cfg)
    out = []
    for t in range(0, t_ns + W * MS, MS):
        if t <= t_ns:                            # nothing comes after the window's state
            step.add_plans(plans_at.get(t, []))
        st = _state(cfg, t if t <= t_ns else t_ns)
        st = dataclasses.replace(st, t_ns=t)
        sp = step.setpoint(st)
        if t >= t_ns:
            out.append((sp.q_des, sp.qd_des, sp.tau_ff))
    return out


@pytest.mark.parametrize("case", ["on_plan", "plan_takes_over", "plans_stop", "held"])
def test_a_window_is_the_setpoints_tick_by_tick_from_the_same_state(case):
    # plans every 10 ms; "plan_takes_over": a plan starting inside the window (tick-by-tick path);
    # "plans_stop": the last plan goes stale inside the window and the blend into the hold begins
    cfg = _cfg("interpolator.hold_update_s=1.0")     # no hold re-solve inside the windows
    after = int(cfg.interpolator.hold_after_s * 1e9)
    if case in ("plans_stop", "held"):        # "held": the window inside the full hold after it
        plans_at = {t: [_plan(t // MS, t, seed=t)] for t in range(0, 41 * MS, 10 * MS)}
        t_win = 40 * MS + after - 4 * MS
        if case == "held":
            t_win += 100 * MS
    else:
        plans_at = {t: [_plan(t // MS, t, seed=t)] for t in range(0, 400 * MS, 10 * MS)}
        t_win = 304 * MS if case == "on_plan" else 296 * MS
        if case == "plan_takes_over":           # the plan of t = 300 ms is in hand (it arrived early)
            plans_at[296 * MS] = plans_at.pop(300 * MS)
            plans_at[296 * MS] = [dataclasses.replace(plans_at[296 * MS][0], t_start_ns=300 * MS)]
    win = InterpolatorStep(cfg)
    for t in range(0, t_win + 1, 4 * MS):                   # windows every 4 ticks, as in realtime
        for tp in range(t - 3 * MS, t + 1, MS):
            win.add_plans(plans_at.get(tp, []))
        sp = win.window(_state(cfg, t), W, MS)
    assert sp.t_ns == t_win and sp.ticks == W and sp.step_ns == MS
    if case in ("on_plan", "plan_takes_over"):    # the one-pass paths were taken (also across a take-over)
        assert win._ahead_on_plan(t_win, W, MS) is not None
    if case == "held":
        assert win.core.mode == "hold" and win._ahead_in_hold(t_win, W, MS) is not None
        assert sp.fallback and np.all(sp.ahead[:, 1] == 0.0)
    want = _tick_by_tick(cfg, plans_at, t_win)
    for j, (got, exp) in enumerate(zip(_rows(sp), want)):
        for g, e in zip(got, exp):
            np.testing.assert_allclose(g, e, rtol=1e-12, atol=1e-12, err_msg=f"{case}: tick {j}")
    if case == "plans_stop":   # the window crosses into the blend: the rows are not all the plan's
        assert not np.allclose(_rows(sp)[0][2], _rows(sp)[-1][2])


def test_a_window_changes_nothing_the_next_one_computes_again():
    """Windows every 4 ticks give, at each window's own tick, exactly the setpoint of a step that
    served every tick: the ticks ahead are computed on a copy and forgotten."""
    cfg = _cfg()
    plans_at = {t: [_plan(t // MS, t, seed=t)] for t in range(0, 120 * MS, 10 * MS)}
    a, b = InterpolatorStep(cfg), InterpolatorStep(cfg)
    for t in range(0, 300 * MS, MS):                # the plans stop at 110 ms: blend and hold
        a_due = t % (4 * MS) == 0
        for s in (a, b):
            s.add_plans(plans_at.get(t, []))
        sb = b.window(_state(cfg, t), 1, MS)
        if a_due:
            sa = a.window(_state(cfg, t), W, MS)
            for x, y in zip(_rows(sa)[0], (sb.q_des, sb.qd_des, sb.tau_ff)):
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=f"t = {t}")
            assert sa.fallback == sb.fallback
    assert b.core.mode == "hold" and a.core.mode == "hold"
    assert a.core.hold.entries == b.core.hold.entries == 1
    assert b.ticks_covered == 300                  # every tick once ...
    assert a.ticks_covered == 296 + W              # ... up to the last window's end (296 + 9 ms)


def test_window_relation_is_a_config_error():
    with pytest.raises(ConfigError, match="window_every_ticks"):
        _cfg("interpolator.window_ticks=4", "interpolator.window_every_ticks=4")
    _cfg("interpolator.window_ticks=1", "interpolator.window_every_ticks=4")     # one per state: fine


def test_states_come_one_per_window_in_realtime_and_every_tick_otherwise():
    from shared.config import state_every_ticks
    assert state_every_ticks(load_stack_config(mode="realtime")) == load_stack_config().interpolator.window_every_ticks
    assert state_every_ticks(_cfg("interpolator.window_ticks=1")) == 1                 # one setpoint per state
    assert state_every_ticks(load_stack_config(mode="lockstep")) == 1


def _window(t_ns, seq, rows):
    """A window whose tick j has q_des = rows[j] (one value for every joint), kp 50, kd 2."""
    rows = np.asarray(rows, float)
    full = np.repeat(rows[:, None], NJ, axis=1)
    ahead = np.zeros((len(rows) - 1, 3, NJ))
    ahead[:, 0] = full[1:]
    return Setpoint(seq=seq, t_ns=t_ns, plan_seq=0, fallback=False, q_des=full[0], qd_des=np.zeros(NJ),
                    tau_ff=np.zeros(NJ), kp=np.full(NJ, 50.0), kd=np.full(NJ, 2.0),
                    ahead=ahead, step_ns=MS if len(rows) > 1 else 0)


def test_motor_sim_steps_each_tick_with_the_windows_setpoint_for_it():
    cfg = _cfg()
    step = MotorSimStep(cfg, lockstep=False)
    ctrl = []
    step.tick([_window(0, 0, [0.1, 0.2, 0.3, 0.4])])
    ctrl.append(step.plant.d.ctrl[0])
    for _ in range(2):                              # no message: the window's next ticks
        step.tick([])
        ctrl.append(step.plant.d.ctrl[0])
    step.tick([_window(2 * MS, 1, [0.7, 0.8, 0.9])])   # a newer window (from the state at 2 ms) takes over
    ctrl.append(step.plant.d.ctrl[0])
    step.tick([])
    ctrl.append(step.plant.d.ctrl[0])
    step.tick([])                                   # past the window's end: its last setpoint is held
    ctrl.append(step.plant.d.ctrl[0])
    np.testing.assert_allclose(ctrl, [50 * 0.1, 50 * 0.2, 50 * 0.3, 50 * 0.8, 50 * 0.9, 50 * 0.9])
    f = step.plant.setpoint_figures()
    assert f["ticks"] == 6 and f["ticks_new_setpoint"] == 5
    # latency: 0, 1, 2 ticks after the state at 0; 1, 2 after the state at 2 ms
    assert [f[f"latency_ticks_{k}"] for k in range(3)] == [1, 2, 2]
    assert step.counts["setpoints_used"] == 2


def test_motor_sim_times_out_from_the_windows_end():
    cfg = _cfg()
    step = MotorSimStep(cfg, lockstep=False)
    timeout_ticks = int(round(cfg.motor_sim.setpoint_timeout_s * 1e3))
    step.tick([_window(0, 0, [0.0] * 5)])           # covers ticks 0..4
    for _ in range(4 + timeout_ticks):
        step.tick([])
    assert not step.fallback
    step.tick([])
    assert step.fallback and step.counts["setpoint_timeouts"] == 1


def test_a_late_window_is_still_taken():
    """A window all of whose ticks are past (it came late) is newer than what is held: its last."""
    cfg = _cfg()
    step = MotorSimStep(cfg, lockstep=False)
    for _ in range(6):
        step.tick([])
    step.tick([_window(MS, 0, [0.1, 0.2])])         # ticks 1, 2; the plant is at 6 ms
    assert step.plant.d.ctrl[0] == pytest.approx(50 * 0.2)
    assert step.plant.setpoint_figures()["latency_ticks_5"] == 1


def test_placement_split_and_when_it_applies():
    assert split({0, 1}) == ({1}, {0})
    assert split({0, 2, 5, 7}) == ({7}, {0, 2, 5})
    assert split({3}) is None
    assert not Placement("planner", "lockstep", "auto").active
    assert not Placement("planner", "realtime", "off").active


def test_the_one_pass_check_leaves_the_hold_as_it_was():
    """Looking at the window's end (the plan stale there) must not put the hold on probation."""
    cfg = _cfg()
    step = InterpolatorStep(cfg)
    h = step.core.hold
    after = h.after_ns
    for t in range(0, 200 * MS, MS):             # plans every 10 ms up to 100 ms: on the plans
        step.add_plans([_plan(t // MS, t, seed=t)] if t % (10 * MS) == 0 and t <= 100 * MS else [])
        step.window(_state(cfg, t), 1, MS)
        if t == 100 * MS + after - 5 * MS:       # the newest plan goes stale 5 ms ahead
            before = dict(h.__dict__)
            assert step._ahead_on_plan(t, W, MS) is None
            assert h.__dict__ == before and not h.probation
            break
