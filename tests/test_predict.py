"""Predictive delay compensation (services/planner/predict.py): the rollout along the executed
plans, the realtime delay estimate, and short lockstep walks at 30 ms delay."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.messages import Plan, VelocityCommand
from shared.robot.layout import NC, NJ, NV
from services.planner.predict import DelayEstimate, Rollout, plan_state

MS = 1_000_000


def _plan(t_start_ns, q_rate, v0=0.0, horizon_s=0.1):
    """A plan whose every coordinate moves at ``q_rate`` per second from 0 and whose velocity is
    ``v0`` + ``q_rate`` t (two knots)."""
    knots = np.array([0.0, horizon_s])
    q = np.stack([np.zeros(NV), np.full(NV, q_rate * horizon_s)])
    v = np.stack([np.full(NV, v0), np.full(NV, v0 + q_rate * horizon_s)])
    return Plan(seq=0, t_ns=max(0, t_start_ns - 10 * MS), t_start_ns=t_start_ns, mode="nmpc", backend="osqp",
                knots_s=knots, q=q, v=v, tau=np.zeros((1, NJ)), forces=np.zeros((1, NC, 3)),
                contact=np.ones((1, NC)), timing_ms={}, residuals={}, margins={})


def test_plan_state_is_evaluated_on_the_plans_own_time_base():
    p = _plan(50 * MS, 2.0)
    q, v = plan_state(p, 75 * MS)
    assert np.allclose(q, 2.0 * 0.025) and np.allclose(v, 2.0 * 0.025)
    q, _ = plan_state(p, 40 * MS)                      # before its start: held at knot 0
    assert np.allclose(q, 0.0)


def test_rollout_adds_the_increments_of_the_plan_in_use_on_each_piece():
    r = Rollout()
    r.add(_plan(0, 1.0))
    r.add(_plan(20 * MS, 3.0))
    q0, v0 = np.full(NV, 0.5), np.full(NV, -0.2)
    q, v = r.predict(10 * MS, q0, v0, 30 * MS)
    # 10..20 ms on the first plan (rate 1), 20..30 ms on the second (rate 3)
    assert np.allclose(q, 0.5 + 1.0 * 0.010 + 3.0 * 0.010)
    assert np.allclose(v, -0.2 + 1.0 * 0.010 + 3.0 * 0.010)
    q, _ = r.predict(10 * MS, q0, v0, 10 * MS)           # zero delay: the measured state
    assert np.allclose(q, q0)


def test_rollout_without_a_plan_in_use_keeps_the_measured_state():
    r = Rollout()
    q, v = r.predict(0, np.ones(NV), np.ones(NV), 30 * MS)
    assert np.allclose(q, 1.0) and np.allclose(v, 1.0)
    r.add(_plan(20 * MS, 1.0))
    q, _ = r.predict(0, np.zeros(NV), np.zeros(NV), 30 * MS)   # only 20..30 ms is covered
    assert np.allclose(q, 0.010)


def test_rollout_forgets_plans_no_longer_in_use():
    r = Rollout(keep_s=0.05)
    for i in range(20):
        r.add(_plan(i * 10 * MS, 1.0))
    assert len(r) <= 7


def test_delay_estimate_is_an_upper_quantile_of_the_ticks_plus_transport_on_the_1khz_grid():
    est = DelayEstimate(initial_s=0.01, transport_s=0.002)
    assert est.value_s == pytest.approx(0.012)           # too few samples: the initial guess
    for x in [0.008] * 45 + [0.030] * 5:                 # 10 % slow ticks
        est.add(x)
    assert est.value_s == pytest.approx(0.010)           # 0.8 quantile 0.008 + 0.002
    for x in [0.030] * 30:
        est.add(x)
    assert est.value_s == pytest.approx(0.032)
    est.add(float("nan"))
    assert est.value_s == pytest.approx(0.032)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("comp", ["predict", "interpolate"])
def test_walk_at_30_ms_delay_needs_the_prediction(comp):
    from wbmpc.harness import run_inproc
    cfg = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati",
                                  "lockstep.delay_s=0.03", f"planner.delay_compensation={comp}"),
                            mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.5, vy=0.0, wz=0.0, height=0.65)
    plans = []
    trace = run_inproc(cfg, ((0.0, cmd),), 2.5, on_message=lambda m: plans.append(m) if isinstance(m, Plan) else None)
    if comp == "predict":
        assert not trace.fell
        assert all(p.t_start_ns == p.t_ns + 30 * MS for p in plans)
        _, q, _ = trace.arrays()
        assert q[-1, 0] > 0.5                            # it walked forward
    else:
        assert all(p.t_start_ns == p.t_ns for p in plans)
        assert trace.fell                                # the delay the prediction removes


def test_the_realtime_delay_estimate_adds_the_interpolators_window_period_to_the_transport():
    from shared.config import load_stack_config, plan_wait_s
    rt = load_stack_config(mode="realtime")
    every = rt.interpolator.window_every_ticks
    assert plan_wait_s(rt) == pytest.approx(every * rt.motor_sim.io_dt)
    assert plan_wait_s(load_stack_config(mode="lockstep")) == pytest.approx(rt.motor_sim.io_dt)
    rt15 = load_stack_config(mode="realtime", sets=("interpolator.window_every_ticks=15",))
    assert plan_wait_s(rt15) == pytest.approx(15 * rt.motor_sim.io_dt)
    from services.planner.step import PlannerStep
    est = PlannerStep(rt15).planner.estimate               # the realtime planner's running estimate
    assert est.transport_s == pytest.approx(rt15.planner.delay_transport_s + 15 * rt.motor_sim.io_dt)
