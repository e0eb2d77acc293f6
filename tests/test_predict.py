"""Predictive delay compensation (services/planner/predict.py): the rollout along the executed
plans, the joints' error model (the motor PD), the realtime delay estimate, and short lockstep walks
at 30 ms delay and at 50 plans/s."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.errors import ModelError
from shared.messages import Plan, VelocityCommand
from shared.robot.layout import JOINT_NAMES, NC, NJ, NV
from services.planner.predict import DelayEstimate, JointTracking, Rollout, pd_transition, plan_state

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


@pytest.mark.parametrize("kp,kd,inertia", [(50.0, 2.0, 0.015), (50.0, 2.0, 0.19), (50.0, 2.0, 0.02),
                                            (0.0, 2.0, 0.05), (50.0, 0.0, 0.1)])
def test_pd_transition_is_the_matrix_exponential_of_the_joints_error_dynamics(kp, kd, inertia):
    # over-damped, under-damped, critically damped (I = kd^2 / 4 kp), damping only, undamped
    from scipy.linalg import expm
    for h in (0.001, 0.02, 0.1):
        E = pd_transition(np.array([inertia]), kp, kd, h)[0]
        assert np.allclose(E, expm(np.array([[0.0, 1.0], [-kp / inertia, -kd / inertia]]) * h),
                           rtol=1e-10, atol=1e-12)


def test_joint_tracking_uses_the_planners_model_at_the_nominal_stance():
    import mujoco
    from shared.robot.model import load_mujoco
    from shared.robot.stance import nominal_qpos
    cfg = load_stack_config()
    jt = JointTracking.at_stance(cfg.planner.stance, cfg.motor_sim.kp, cfg.motor_sim.kd)
    m = load_mujoco()                                   # the plant's model, the same stance
    d = mujoco.MjData(m)
    d.qpos[:] = nominal_qpos(cfg.planner.stance)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    assert np.allclose(jt.inertia, np.diag(M)[6:], rtol=1e-9)   # armature included in both
    assert (jt.kp, jt.kd) == (cfg.motor_sim.kp, cfg.motor_sim.kd)
    with pytest.raises(ModelError):
        JointTracking(np.zeros(NJ), 50.0, 2.0)


def test_rollout_decays_the_joints_error_to_the_plan_and_carries_the_bases():
    tr = JointTracking(np.full(NJ, 0.02), 50.0, 2.0)
    one = Rollout(tracking=tr)
    one.add(_plan(0, 1.0))                              # q = v = t on it
    q, v = one.predict(10 * MS, np.full(NV, 0.010), np.full(NV, 0.010), 30 * MS)
    assert np.allclose(q, 0.030) and np.allclose(v, 0.030)   # on the plan: it is followed
    eq, ev = 0.05, -0.4                                 # off it: the base keeps its error ...
    q, v = one.predict(10 * MS, np.full(NV, 0.010 + eq), np.full(NV, 0.010 + ev), 30 * MS)
    assert np.allclose(q[:6], 0.030 + eq) and np.allclose(v[:6], 0.030 + ev)
    e = tr.transition(20 * MS)[0] @ np.array([eq, ev])  # ... each joint's decays under the PD
    assert np.allclose(q[6:], 0.030 + e[0]) and np.allclose(v[6:], 0.030 + e[1])
    assert abs(tr.transition(20 * MS)[0, 1, 1]) < 0.1   # a velocity error is gone in 20 ms
    # two plans: the error is taken to the plan in use on each piece (the second starts at q = v = 0)
    two = Rollout(tracking=tr)
    two.add(_plan(0, 1.0))
    two.add(_plan(20 * MS, 3.0))
    q, v = two.predict(10 * MS, np.full(NV, 0.010 + eq), np.full(NV, 0.010 + ev), 30 * MS)
    e1 = tr.transition(10 * MS)[0] @ np.array([eq, ev])          # to the first plan at 20 ms
    e2 = tr.transition(10 * MS)[0] @ (np.array([0.020, 0.020]) + e1)   # to the second at 30 ms
    assert np.allclose(q[6:], 0.030 + e2[0]) and np.allclose(v[6:], 0.030 + e2[1])
    assert np.allclose(q[:6], 0.010 + eq + 0.010 + 0.030)       # the base: both plans' increments
    # without tracking the error is carried whole (delay_joint_error: carry)
    carry = Rollout()
    carry.add(_plan(0, 1.0))
    q, v = carry.predict(10 * MS, np.full(NV, 0.010 + eq), np.full(NV, 0.010 + ev), 30 * MS)
    assert np.allclose(q, 0.030 + eq) and np.allclose(v, 0.030 + ev)


def test_a_late_plan_is_rolled_along_from_when_it_is_taken():
    r = Rollout()
    r.add(_plan(0, 1.0))
    r.add(_plan(20 * MS, 3.0), used_from_ns=25 * MS)     # came 5 ms after its start
    q, _ = r.predict(10 * MS, np.zeros(NV), np.zeros(NV), 30 * MS)
    # 10..25 ms on the first plan, 25..30 ms on the second (evaluated on its own time base)
    assert np.allclose(q, 1.0 * 0.015 + 3.0 * 0.005)
    r.add(_plan(40 * MS, 1.0), used_from_ns=35 * MS)     # early: from its start, as without
    q, _ = r.predict(30 * MS, np.zeros(NV), np.zeros(NV), 45 * MS)
    assert np.allclose(q, 3.0 * 0.010 + 1.0 * 0.005)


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


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("joint_error", ["decay", "carry"])
def test_walk_at_50_plans_per_second_needs_the_joints_error_to_decay(joint_error):
    """At 50 plans/s and 20 ms of delay the carried joint error oscillates at half the plan rate
    (the arms' joints first) until the robot falls; decaying as the motor PD makes it, it walks."""
    from wbmpc.harness import run_inproc
    cfg = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati",
                                  "planner.rate_hz=50", "lockstep.delay_s=0.02",
                                  f"planner.delay_joint_error={joint_error}"), mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.5, vy=0.0, wz=0.0, height=0.65)
    trace = run_inproc(cfg, ((0.0, cmd),), 4.0, wire=False)
    t, q, v = trace.arrays()
    arms = [6 + j for j, name in enumerate(JOINT_NAMES) if "shoulder" in name or "elbow" in name]
    speed = np.abs(v[:, arms]).max(axis=1)               # the arms' fastest joint [rad/s]
    if joint_error == "decay":
        assert not trace.fell
        assert q[-1, 0] > 0.8                            # walked forward (0.5 m/s from t = 0)
        assert speed[t >= 1_000 * MS].max() < 5.0        # the start's transient gone
    else:
        assert trace.fell
        down = int(np.argmax(q[:, 2] < 0.5))             # the torso on its way down
        assert speed[max(0, down - 500):down].max() > 20.0   # the oscillation that brought it down


def test_the_first_plans_tick_is_left_out_of_the_realtime_delay_estimate():
    """The first plan runs the NMPC's init_iterations SQP iterations (~10 ticks' time): not a sample
    of the delay the next plans will have."""
    from services.planner.step import PlannerStep
    from shared.messages import State
    from shared.robot.stance import nominal_qpos
    rt = load_stack_config(mode="realtime", sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati"))
    pred = PlannerStep(rt).planner
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0, height=0.65)
    q0 = nominal_qpos(rt.planner.stance)
    plans = [pred.plan(State(seq=i, t_ns=i * 10 * MS, q=q0, v=np.zeros(NV), fell=False), cmd) for i in range(3)]
    ticks = [p.timing_ms["total"] * 1e-3 for p in plans]
    assert list(pred.estimate.samples) == pytest.approx(ticks[1:])
    # each plan rolled along from its start, or from when its tick and the allowance say it is taken
    # (the first from its start: motor_sim's clock waits for it)
    starts = dict(zip([id(p) for p in pred.rollout._plans], pred.rollout._starts))
    assert starts[id(plans[0])] == plans[0].t_start_ns
    for p in plans[1:]:
        taken = p.t_ns + int(round((p.timing_ms["total"] * 1e-3 + pred.estimate.transport_s) * 1e3)) * MS
        assert starts[id(p)] == max(p.t_start_ns, taken)
    pred.reset()                                          # a new episode: its first plan left out too
    pred.plan(State(seq=0, t_ns=0, q=q0, v=np.zeros(NV), fell=False), cmd)
    assert len(pred.estimate.samples) == 0
