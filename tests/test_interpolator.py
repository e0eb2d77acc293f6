"""Interpolator core: exact at knots, continuous, delay compensation, fallback timing."""
import numpy as np
from hypothesis import given, settings, strategies as st

from shared.config import load_stack_config
from shared.messages import Plan
from shared.robot.layout import NJ, NV
from services.interpolator.core import Interpolator, PlanSelector, evaluate
from services.interpolator.node import required_plan_t0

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
