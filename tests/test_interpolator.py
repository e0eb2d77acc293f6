"""Interpolator core and step: exact at knots, continuous, delay compensation, fallback timing, and
the step's policy (plan acceptance, clock resets, state skipping and gaps, the lockstep rule)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from shared.config import load_stack_config
from shared.messages import Plan, State
from shared.robot.layout import NJ, NQ, NV
from services.interpolator.core import Interpolator, PlanSelector, evaluate
from services.interpolator.step import InterpolatorStep, required_plan_t0

CFG = load_stack_config()


def make_plan(seed=0, t0_ns=0, n=33, dt=0.025, n_tau=2, seq=0, knots=None):
    rng = np.random.default_rng(seed)
    knots = np.arange(n) * dt if knots is None else knots
    n = len(knots)
    return Plan(seq=seq, t_ns=t0_ns, mode="nmpc", backend="osqp", knots_s=knots,
                q=rng.normal(size=(n, NV)), v=rng.normal(size=(n, NV)), tau=rng.normal(size=(n_tau, NJ)),
                forces=np.zeros((n - 1, 4, 3)), contact=np.ones((n - 1, 4)),
                timing_ms={}, residuals={}, margins={})


def random_knots(rng, n):
    return np.concatenate([[0.0], np.cumsum(rng.uniform(0.005, 0.05, n - 1))])


@given(st.integers(0, 10_000), st.integers(2, 40))
@settings(max_examples=200, deadline=None, derandomize=True)
def test_exact_at_knots(seed, n):
    rng = np.random.default_rng(seed)
    plan = make_plan(seed, knots=random_knots(rng, n), n_tau=min(2, n))
    for k, s in enumerate(plan.knots_s):
        q, qd, tau = evaluate(plan, s)
        np.testing.assert_allclose(q, plan.q[k, 6:], atol=1e-12)
        np.testing.assert_allclose(qd, plan.v[k, 6:], atol=1e-12)
        np.testing.assert_allclose(tau, plan.tau[min(k, plan.tau.shape[0] - 1)], atol=1e-12)


@given(st.integers(0, 10_000))
@settings(max_examples=100, deadline=None, derandomize=True)
def test_continuous_and_linear_between_knots(seed):
    rng = np.random.default_rng(seed)
    plan = make_plan(seed, knots=random_knots(rng, 12))
    eps = 1e-9
    for s in plan.knots_s[1:-1]:               # no jump across a knot
        a, b = evaluate(plan, s - eps), evaluate(plan, s + eps)
        for x, y in zip(a, b):
            assert np.abs(x - y).max() < 1e-6
    k = 3
    s0, s1 = plan.knots_s[k], plan.knots_s[k + 1]
    mid = evaluate(plan, 0.5 * (s0 + s1))[0]
    np.testing.assert_allclose(mid, 0.5 * (plan.q[k, 6:] + plan.q[k + 1, 6:]), atol=1e-12)


def test_torque_held_after_its_last_knot():
    plan = make_plan(1, n_tau=2)
    for s in (0.025, 0.03, 0.4, 0.8):
        np.testing.assert_allclose(evaluate(plan, s)[2], plan.tau[1], atol=1e-12)


@given(st.integers(0, 10_000), st.integers(0, 10**9), st.integers(0, 800_000_000))
@settings(max_examples=200, deadline=None, derandomize=True)
def test_delay_compensation_evaluates_at_t_minus_t0(seed, t0_ns, offset_ns):
    """The sample at time t uses the plan at s = t - t0 (the paper's delay compensation)."""
    plan = make_plan(seed, t0_ns=t0_ns)
    interp = Interpolator(CFG.interpolator, 50.0, 2.0)
    sel = PlanSelector(0)
    sel.add(plan)
    t = t0_ns + offset_ns
    s = interp.sample(sel.select(t), t)
    assert not s.fallback and s.plan_seq == plan.seq
    q, qd, tau = evaluate(plan, offset_ns * 1e-9)
    np.testing.assert_array_equal(s.q_des, q)
    np.testing.assert_array_equal(s.qd_des, qd)
    np.testing.assert_array_equal(s.tau_ff, tau)


def test_fallback_when_missing_stale_or_not_yet_usable():
    interp = Interpolator(CFG.interpolator, 50.0, 2.0)
    sel = PlanSelector(delay_ns=10_000_000)
    s = interp.sample(sel.select(0), 0)
    assert s.fallback and np.all(s.kp == 0) and np.all(s.kd == CFG.interpolator.fallback_kd)
    assert np.all(s.tau_ff == 0) and np.all(s.qd_des == 0)
    plan = make_plan(0, t0_ns=100_000_000)       # horizon 0.8 s
    sel.add(plan)
    assert sel.select(105_000_000) is None       # before t0 + delay
    assert sel.select(110_000_000) is plan       # usable from t0 + delay
    assert sel.select(900_000_000) is plan       # t0 + horizon: still valid
    assert sel.select(900_000_001) is None       # one ns past the horizon: stale
    assert interp.sample(None, 0).fallback
    assert interp.fallback_ticks == 2


def test_fallback_timing_after_plans_stop():
    """With plans stopping at t0 = 1 s, setpoints come from the plan until t0 + horizon, then fall back."""
    interp = Interpolator(CFG.interpolator, 50.0, 2.0)
    sel = PlanSelector(0)
    for k in range(11):
        sel.add(make_plan(k, t0_ns=k * 100_000_000, seq=k))
    first_fallback = None
    for t in range(0, 3_000_000_000, 1_000_000):
        s = interp.sample(sel.select(t), t)
        if s.fallback:
            first_fallback = t
            break
    assert first_fallback == 1_000_000_000 + 800_000_000 + 1_000_000


def test_selector_rejects_old_and_duplicate_plans():
    sel = PlanSelector(0)
    assert sel.add(make_plan(0, t0_ns=50, seq=5))
    assert not sel.add(make_plan(0, t0_ns=50, seq=5))      # duplicate
    assert not sel.add(make_plan(0, t0_ns=40, seq=6))      # older t0
    assert sel.add(make_plan(0, t0_ns=60, seq=7))
    assert sel.rejected_old == 2
    assert sel.select(70).seq == 7


def test_lockstep_required_plan():
    P, D = 10_000_000, 10_000_000
    assert required_plan_t0(0, P, D) is None
    assert required_plan_t0(9_000_000, P, D) is None
    assert required_plan_t0(10_000_000, P, D) == 0
    assert required_plan_t0(19_000_000, P, D) == 0
    assert required_plan_t0(20_000_000, P, D) == 10_000_000
    assert required_plan_t0(5_000_000, P, 0) == 0


# ----------------------------------------------------------------------------- the step's policy
MS = 1_000_000
# the plan policy alone: without the stance hold (tests/test_hold.py), no usable plan is damping
RT = load_stack_config(mode="realtime", sets=("interpolator.hold=false",))
LS = load_stack_config(mode="lockstep", sets=("interpolator.hold=false",))


def state(t_ns, seq=0):
    q = np.zeros(NQ)
    q[3] = 1.0
    return State(seq=seq, t_ns=t_ns, q=q, v=np.zeros(NV), fell=False)


def served(step, t_ns, plans=(), wall_s=None):
    """Feed one state at ``t_ns`` and ``plans``; the setpoint served (None: the state was not new)."""
    st = step.take_states([state(t_ns)], wall_s)
    if st is None:
        return None
    step.add_plans(plans)
    return step.setpoint(st)


def test_step_uses_a_plan_at_t_minus_t0_and_numbers_the_setpoints():
    step = InterpolatorStep(RT)
    p = make_plan(4, t0_ns=100 * MS, seq=3)
    sp0 = served(step, 100 * MS, [p])
    sp1 = served(step, 137 * MS)
    assert (sp0.seq, sp1.seq) == (0, 1) and not sp1.fallback and sp1.plan_seq == 3
    q, qd, tau = evaluate(p, 37 * MS * 1e-9)
    np.testing.assert_array_equal(sp1.q_des, q)
    np.testing.assert_array_equal(sp1.tau_ff, tau)
    assert step.figures()["ticks"] == 2 and step.figures()["fallback"] is False


def test_step_rejects_duplicate_and_older_plans_and_counts_them():
    step = InterpolatorStep(RT)
    a, b = make_plan(0, t0_ns=10 * MS, seq=1), make_plan(1, t0_ns=20 * MS, seq=2)
    served(step, 20 * MS, [a, b, b, a])
    f = step.figures()
    assert f["plans_duplicate"] == 1 and f["plans_rejected_old"] == 1
    assert served(step, 21 * MS).plan_seq == 2


def test_step_drops_expired_and_future_plans_and_uses_a_late_one_inside_its_horizon():
    step = InterpolatorStep(RT)
    served(step, 1000 * MS)
    expired = make_plan(0, t0_ns=100 * MS, seq=0)          # horizon 0.8 s: over at 0.9 s
    future = make_plan(1, t0_ns=1900 * MS, seq=1)          # more than a horizon ahead
    late = make_plan(2, t0_ns=500 * MS, seq=2)             # 0.5 s old: still usable
    sp = served(step, 1001 * MS, [expired, future, late])
    f = step.figures()
    assert f["plans_expired"] == 1 and f["plans_future"] == 1
    assert not sp.fallback and sp.plan_seq == 2
    np.testing.assert_array_equal(sp.q_des, evaluate(late, 501 * MS * 1e-9)[0])
    sp = served(step, 1301 * MS)                           # past the late plan's horizon
    assert sp.fallback and sp.plan_seq == -1 and np.all(sp.kp == 0)
    assert step.figures()["fallback"] is True and step.figures()["fallback_ticks"] == 2   # + the first tick


def test_step_skips_old_states_and_serves_the_newest_of_a_batch():
    step = InterpolatorStep(RT)
    st = step.take_states([state(t) for t in (1 * MS, 3 * MS, 2 * MS, 4 * MS)])
    assert st.t_ns == 4 * MS
    assert step.take_states([state(4 * MS)]) is None
    f = step.figures()
    assert f["states_skipped"] == 2 and f["states_old"] == 2


def test_step_clock_reset_starts_over_and_drops_the_old_clocks_queued_plans():
    step = InterpolatorStep(RT)
    served(step, 500 * MS, [make_plan(0, t0_ns=490 * MS, seq=40)])
    old_clock = make_plan(1, t0_ns=510 * MS, seq=41)       # queued while motor_sim restarted
    new_clock = make_plan(2, t0_ns=0, seq=0)               # older than the held plan: a new clock
    sp = served(step, 0, [old_clock, new_clock])
    f = step.figures()
    assert f["clock_resets"] == 1 and f["plans_future"] == 1 and f["plans_rejected_old"] == 0
    assert not sp.fallback and sp.plan_seq == 0
    assert any("went back" in text for _, text in step.notes.drain())


def test_step_counts_realtime_state_gaps_from_the_wall_clock_given():
    step = InterpolatorStep(RT)
    for i, wall in enumerate((0.0, 0.001, 0.35, 0.351)):
        served(step, (i + 1) * MS, wall_s=wall)
    f = step.figures()
    assert f["state_gaps"] == 1 and f["state_gap_max_s"] == pytest.approx(0.349)
    lock = InterpolatorStep(LS)                            # lockstep: wall time means nothing
    for i, wall in enumerate((0.0, 5.0)):
        served(lock, (i + 1) * MS, [make_plan(0, t0_ns=0)] if i == 0 else (), wall_s=wall)
    assert lock.figures()["state_gaps"] == 0


def test_step_lockstep_names_the_plan_it_needs_until_it_is_in_hand():
    step = InterpolatorStep(LS)                            # 100 Hz planner, delay 10 ms
    assert step.missing_plan_t0(5 * MS) is None            # before t0 + delay of the first plan
    step.take_states([state(10 * MS)])
    assert step.missing_plan_t0(10 * MS) == 0
    step.add_plans([make_plan(0, t0_ns=0, seq=0)])
    assert step.missing_plan_t0(10 * MS) is None
    assert step.missing_plan_t0(20 * MS) == 10 * MS
    assert InterpolatorStep(RT).missing_plan_t0(20 * MS) is None
