"""The coarse NMPC for slow ticks (services/planner/nmpc/coarse.py): the switch's policy, the hand-over
between the two NMPCs, a lockstep walk switched back and forth, and where the planner has one."""
import dataclasses

import numpy as np
import pytest

from shared.config import CoarseConfig, load_stack_config
from shared.errors import ConfigError, WbmpcError
from shared.messages import Plan, State, VelocityCommand
from services.planner.nmpc.coarse import CoarseSwitch, SwitchingNmpc

MS = 1_000_000
S = 1_000_000_000
CFG = CoarseConfig(dt_s=0.05, slow_tick=0.8, fast_tick=0.6, cost_ratio=2.0, dwell_s=2.0, dwell_max_s=8.0,
                   window=10, take_over_iterations=2)


def _feed(sw, tick_ms, coarse, t0_ns, n, dt_ns=10 * MS):
    """n ticks of tick_ms at level coarse from t0_ns, one per dt_ns; the levels returned."""
    return [sw.observe(tick_ms * 1e-3, coarse, t0_ns + i * dt_ns) for i in range(n)]


# ------------------------------------------------------------------ the policy
def test_long_fine_ticks_switch_to_coarse_after_a_full_window_and_short_ones_never():
    sw = CoarseSwitch(CFG, 0.01)
    assert _feed(sw, 7.9, False, 0, 50) == [False] * 50         # below 0.8 of 10 ms: stays fine
    sw = CoarseSwitch(CFG, 0.01)
    levels = _feed(sw, 8.5, False, 0, 10)
    assert levels == [False] * 9 + [True] and sw.switches == 1  # the tenth tick fills the window
    sw = CoarseSwitch(CFG, 0.01)                                 # the median, not one long tick
    levels = [sw.observe(t, False, i * 10 * MS) for i, t in enumerate([0.1] + [0.005] * 20)]
    assert not any(levels)


def test_back_to_fine_only_after_the_dwell_and_below_the_fast_threshold():
    sw = CoarseSwitch(CFG, 0.01)
    _feed(sw, 12.0, False, 0, 10)                                # coarse at t = 90 ms
    assert sw.coarse
    # 3.5 ms coarse ticks: x 2 = 7 ms, between fast (6) and slow (8): stays coarse however long
    assert not any(not c for c in _feed(sw, 3.5, True, 100 * MS, 500))
    sw = CoarseSwitch(CFG, 0.01)
    _feed(sw, 12.0, False, 0, 10)
    levels = _feed(sw, 2.5, True, 100 * MS, 300)                 # x 2 = 5 ms: fast enough ...
    back = levels.index(False)
    t_back = 100 * MS + back * 10 * MS
    assert 2.0 * S <= t_back - 90 * MS < 2.0 * S + 10 * MS      # ... from the dwell on, and not before
    assert sw.switches == 2


def test_a_fine_spell_shorter_than_the_dwell_doubles_it_up_to_the_cap_and_a_long_one_resets_it():
    sw = CoarseSwitch(CFG, 0.01)
    t = 0
    dwells = []
    for _ in range(4):                        # fine too slow right after every return: bounces
        _feed(sw, 12.0, False, t, 10)
        t += 10 * 10 * MS
        dwells.append(sw.dwell_s)
        levels = _feed(sw, 2.0, True, t, 2000)
        t += (levels.index(False) + 1) * 10 * MS
    assert dwells == [2.0, 4.0, 8.0, 8.0]     # doubled at each bounce, capped at dwell_max_s
    _feed(sw, 5.0, False, t, 1000)            # fine for 10 s: longer than the dwell
    t += 1000 * 10 * MS
    _feed(sw, 12.0, False, t, 10)
    assert sw.coarse and sw.dwell_s == 2.0


def test_ticks_of_the_other_level_and_unusable_ones_are_not_counted():
    sw = CoarseSwitch(CFG, 0.01)
    assert _feed(sw, 50.0, True, 0, 30) == [False] * 30          # coarse ticks while fine is decided
    for bad in (float("nan"), float("inf"), -1.0):
        assert sw.observe(bad, False, 0) is False
    assert len(sw._ticks) == 0
    with pytest.raises(WbmpcError, match="period"):
        CoarseSwitch(CFG, 0.0)
    _feed(sw, 12.0, False, 0, 10)
    sw.reset()
    assert not sw.coarse and sw.switches == 0 and sw.dwell_s == 2.0 and len(sw._ticks) == 0


# ------------------------------------------------------------------ config and where it is used
def test_the_coarse_config_is_checked():
    c = load_stack_config().planner
    assert c.coarse.dt_s == 0.05 and c.dt_s == 0.025
    with pytest.raises(ConfigError, match="planner.coarse.dt_s: 0.03 is out of range.*whole knots"):
        load_stack_config(sets=("planner.coarse.dt_s=0.03",))
    with pytest.raises(ConfigError, match="planner.coarse.fast_tick: 0.9 is out of range"):
        load_stack_config(sets=("planner.coarse.fast_tick=0.9",))
    with pytest.raises(ConfigError, match="planner.coarse.dwell_max_s"):
        load_stack_config(sets=("planner.coarse.dwell_max_s=1",))
    with pytest.raises(ConfigError, match="cost_ratio"):
        load_stack_config(sets=("planner.coarse.cost_ratio=0.5",))
    # nothing coarser than the planner's own spacing: valid, and off
    assert load_stack_config(sets=("planner.dt_s=0.05",)).planner.coarse.dt_s == 0.05


@pytest.fixture(scope="module")
def nmpcs():
    from services.planner.nmpc.solver import Nmpc
    pc = load_stack_config(sets=("planner.mode=nmpc",)).planner
    return pc, Nmpc(pc), Nmpc(dataclasses.replace(pc, dt_s=pc.coarse.dt_s))


def test_only_a_realtime_nmpc_gets_the_coarse_one():
    from services.planner.core import make_planner
    from services.planner.nmpc.solver import Nmpc
    pc = load_stack_config(sets=("planner.mode=nmpc",)).planner
    rt = make_planner(pc, None, motor_gains=(1.0, 0.1))
    assert isinstance(rt.planner, SwitchingNmpc) and (rt.fine.n, rt.coarse.n) == (32, 16)
    assert rt.n == 32 and rt.stats["coarse"] == 0 and rt.stats["coarse_switches"] == 0
    assert isinstance(make_planner(pc, 0.01).planner, Nmpc)                  # lockstep
    for sets in (("planner.coarse.dt_s=0",), ("planner.dt_s=0.05",)):
        p = load_stack_config(sets=("planner.mode=nmpc", *sets)).planner
        assert isinstance(make_planner(p, None).planner, Nmpc), sets
    with pytest.raises(WbmpcError, match="coarse NMPC has 32 knots"):
        SwitchingNmpc(rt.fine, rt.fine, CoarseSwitch(pc.coarse, 0.01))


# ------------------------------------------------------------------ the hand-over
def _state(t_ns, vx=0.0):
    from shared.robot.stance import nominal_qpos
    cfg = load_stack_config()
    q = nominal_qpos(cfg.planner.stance)
    q[0] += vx * t_ns * 1e-9
    v = np.zeros(len(q) - 1)
    v[0] = vx
    return State(seq=0, t_ns=t_ns, q=q, v=v, fell=False)


def test_the_coarse_nmpc_takes_over_the_fine_ones_solution_gait_and_ramp(nmpcs):
    """After a few fine plans of a walk's start, the coarse NMPC's warm start is the fine solution
    at its own knot times (column by column, linear in time), its gait and command ramp are the fine
    one's (the same objects), its QP starts from zero duals; and the fine one takes over back."""
    from services.planner.nmpc.formulation import NF, NX
    from services.planner.nmpc.gait import schedule
    pc, fine, coarse = nmpcs
    fine.reset(), coarse.reset()
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.4, vy=0.0, wz=0.0, height=0.65)
    for i in range(8):
        fine.plan(_state(i * 10 * MS, 0.05 * i), cmd)
    coarse.backend.y[:] = 1.0
    coarse.take_over(fine)
    assert coarse.gait is fine.gait and coarse.ramp is fine.ramp
    assert not np.any(coarse.backend.y)
    t0 = 80 * MS * 1e-9
    knots = schedule(coarse.gait, t0, coarse.n, coarse.dt).knots_s
    z = coarse._shift(t0, knots)
    tp = fine.t0_prev + fine.knots_prev
    X = fine.z[:fine.lay.f0].reshape(fine.n + 1, NX)
    F = fine.z[fine.lay.f0:fine.lay.t0].reshape(fine.n, NF)
    Xc = z[:coarse.lay.f0].reshape(coarse.n + 1, NX)
    Fc = z[coarse.lay.f0:coarse.lay.t0].reshape(coarse.n, NF)
    for j in (0, 2, 6, NX - 1):
        assert np.allclose(Xc[:, j], np.interp(t0 + knots, tp, X[:, j]), atol=1e-12)
    for j in (2, NF - 1):
        assert np.allclose(Fc[:, j], np.interp(t0 + knots[:-1], tp[:-1], F[:, j]), atol=1e-12)
    assert knots[-1] == pytest.approx(fine.knots_prev[-1])          # the same horizon
    p = coarse.plan(_state(80 * MS, 0.4), cmd)
    assert len(p.knots_s) == 17 and np.isfinite(p.q).all() and coarse.stats["resets"] == 0
    fine.take_over(coarse)
    p = fine.plan(_state(90 * MS, 0.4), cmd)
    assert len(p.knots_s) == 33 and np.isfinite(p.q).all() and fine.stats["resets"] == 0


def test_the_switching_nmpc_plans_with_the_level_its_switch_decides_and_resets_to_fine(nmpcs):
    """A real switch whose slow threshold every real tick exceeds (0.01 of 10 ms): the planner goes
    coarse after a window of fine ticks and stays (no coarse tick is fast enough to come back)."""
    pc, fine, coarse = nmpcs
    fine.reset(), coarse.reset()
    cfg = dataclasses.replace(pc.coarse, slow_tick=0.01, fast_tick=0.005, window=3)
    sp = SwitchingNmpc(fine, coarse, CoarseSwitch(cfg, 0.01))
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.3, vy=0.0, wz=0.0, height=0.65)
    n = [len(sp.plan(_state(i * 10 * MS, 0.03 * i), cmd).knots_s) - 1 for i in range(8)]
    assert n == [32, 32, 32, 16, 16, 16, 16, 16]
    s = sp.stats
    assert s["coarse"] == 1 and s["coarse_plans"] == 5 and s["coarse_switches"] == 1
    (level, text), = sp.notes.drain()
    assert "to the coarse NMPC (N 16, dt 50 ms) for slow ticks: tick median" in text
    sp.reset()
    assert sp.active is fine and sp.stats["coarse_plans"] == 0 and fine.z is None and coarse.z is None
    assert len(sp.plan(_state(0), cmd).knots_s) == 33


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("iterations", [2, 1])
def test_a_lockstep_walk_switched_between_the_two_every_half_second_stays_up(iterations):
    """walk_mixed's first 6 s (standing, then walking forward) in lockstep, the planner switched
    between dt 25 and dt 50 ms every 0.5 s of plant time: no fall. The first plan after a switch
    while walking, against the worst of the three before it: with two SQP iterations at the switch
    (the default) its violation is about theirs (median ratio below 2), with one it jumps (median
    above 2.5; seen 1.12 and 3.59)."""
    from services.commander.profiles import load_scenario
    from services.planner.nmpc.solver import Nmpc
    from services.planner.predict import PredictivePlanner
    from wbmpc.harness import run_inproc

    class Toggle:                    # the switch's interface; its decision from the plant time
        coarse, switches, dwell_s = False, 0, 0.0

        def reset(self):
            self.coarse, self.switches = False, 0

        def observe(self, tick_s, coarse, t_ns):
            c = (t_ns // (S // 2)) % 2 == 1
            self.switches += c != self.coarse
            self.coarse = c
            return c

    cfg = load_stack_config(sets=("planner.mode=nmpc",), mode="lockstep")

    def make(pc):
        return PredictivePlanner(SwitchingNmpc(Nmpc(pc), Nmpc(dataclasses.replace(pc, dt_s=pc.coarse.dt_s)),
                                               Toggle(), iterations), cfg.lockstep.delay_s)
    scen = load_scenario("scenarios/walk_mixed.yaml", cfg.commands, cfg.motor_sim.push_bodies)
    plans = []
    trace = run_inproc(cfg, scen.events, 6.0, wire=False, make_planner=make,
                       on_message=lambda m: plans.append(m) if isinstance(m, Plan) else None)
    assert not trace.fell
    n = np.array([len(p.knots_s) - 1 for p in plans])
    switched = np.flatnonzero(np.diff(n)) + 1
    assert len(switched) >= 10 and set(n) == {16, 32}
    viol = np.array([p.residuals["violation"] for p in plans])
    walking = [i for i in switched if plans[i].t_ns >= 2.5 * S]
    assert len(walking) >= 6
    ratio = float(np.median([viol[i] / viol[i - 3:i].max() for i in walking]))
    print(f"{iterations} SQP iterations at a switch: {len(walking)} switches while walking, violation "
          f"after / worst of the three before: median {ratio:.2f}")
    if iterations == 2:
        assert ratio < 2.0, ratio
    else:
        assert ratio > 2.5, ratio


def test_a_realtime_planner_step_switches_on_its_own_ticks_and_says_so():
    """The realtime planner step as the node runs it, with a slow threshold every real tick exceeds:
    coarse after a window of fine plans, the switch in the step's notes (which the node logs) and in
    its diag figures."""
    from services.planner.step import PlannerStep
    cfg = load_stack_config(mode="realtime", sets=("planner.mode=nmpc", "planner.coarse.slow_tick=0.01",
                                                   "planner.coarse.fast_tick=0.005", "planner.coarse.window=3"))
    step = PlannerStep(cfg)
    step.add_commands([VelocityCommand(seq=1, t_ns=0, t_apply_ns=0, vx=0.3, vy=0.0, wz=0.0, height=0.65)])
    knots = [len(step.tick([_state((i + 1) * 10 * MS, 0.03 * i)]).knots_s) - 1 for i in range(6)]
    assert knots == [32, 32, 32, 16, 16, 16]
    said = [text for _, text in step.notes.drain()]
    assert len(said) == 1 and "to the coarse NMPC" in said[0] and said[0].startswith("t = 0.0")
    f = step.figures()
    assert f["coarse"] == 1 and f["coarse_plans"] == 3 and f["coarse_switches"] == 1
