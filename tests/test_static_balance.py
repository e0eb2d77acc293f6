"""Static balance (services/planner/static_balance.py): force QP, torques, plan, closed loop."""
from __future__ import annotations

import statistics
import time

import mujoco
import numpy as np
import osqp
import pinocchio as pin
import pytest

from shared.config import load_stack_config
from shared.messages import Plan, State
from shared.robot import MODEL_PATH
from shared.robot.conventions import mujoco_to_planner, rot_to_quat, rpy_to_rot
from shared.robot.layout import (CONTACTS, NC, NJ, NV, POSITION_LOWER, POSITION_UPPER,
                                 TORQUE_LIMIT, TOTAL_MASS)
from shared.robot.stance import nominal_qpos
from services.planner.static_balance import N_ROWS, OSQP_SETTINGS, TAU_ROWS, StaticBalance

CFG = load_stack_config().planner
G = 9.81
#: base orientations (roll, pitch, yaw) inside the feasible range; the last two put the
#: friction pyramid resp. the normal-force bound at their limits (see test_bounds_*)
TILTS = [(0.0, 0.0, 0.0), (0.05, 0.0, 0.0), (0.0, -0.05, 0.0), (0.03, 0.04, 0.7),
         (-0.06, -0.03, -2.5)]
ROLL_FRICTION_ACTIVE = (0.105, 0.0, 0.0)
PITCH_NORMAL_ACTIVE = (0.0, 0.094, 0.0)


@pytest.fixture(scope="module")
def sb() -> StaticBalance:
    return StaticBalance(CFG)


@pytest.fixture(scope="module")
def q_nom() -> np.ndarray:
    return nominal_qpos(CFG.stance)


def _qpos(q_nom: np.ndarray, rpy=(0.0, 0.0, 0.0), shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """MuJoCo qpos: nominal joints, base moved by ``shift`` and rotated to ``rpy``."""
    q = q_nom.copy()
    q[:3] += shift
    q[3:7] = rot_to_quat(rpy_to_rot(np.array(rpy, dtype=float)))
    return q


def _state(qpos: np.ndarray, t_ns: int = 0) -> State:
    return State(seq=0, t_ns=t_ns, q=qpos, v=np.zeros(NV), fell=False)


def _pin_q(qpos: np.ndarray) -> np.ndarray:
    """Pinocchio q of MuJoCo qpos, written out here (not through the module under test)."""
    q = np.array(qpos, dtype=float)
    q[3:7] = [qpos[4], qpos[5], qpos[6], qpos[3]]
    return q


def _fext_rnea(model, data, q: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """rnea(q, 0, 0) with the world-frame contact forces given as external joint wrenches.

    Independent of the Jacobian path of the module: each force is turned into a spatial force
    at the world origin, (F, p x F), and moved into its parent joint's local frame.
    """
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    for c, name in enumerate(CONTACTS):
        fid = model.getFrameId(name)
        jid = model.frames[fid].parentJoint
        p = data.oMf[fid].translation
        f_world = pin.Force(forces[c], np.cross(p, forces[c]))
        fext[jid] = fext[jid] + data.oMi[jid].actInv(f_world)
    return pin.rnea(model, data, q, np.zeros(model.nv), np.zeros(model.nv), fext)


# ----------------------------------------------------------------------------- balance
@pytest.mark.parametrize("rpy", TILTS)
def test_forces_balance_gravity(sb, q_nom, rpy):
    qpos = _qpos(q_nom, rpy, shift=(0.3, -0.2, 0.01))
    plan = sb.plan(_state(qpos))
    assert sb.last.solved and sb.last.status == "solved"
    F = plan.forces[0]
    # vertical forces carry the weight
    assert F[:, 2].sum() == pytest.approx(TOTAL_MASS * G, rel=1e-6)
    # base (free-flyer) rows of rnea with the forces applied as external wrenches vanish
    model = pin.buildModelFromMJCF(str(MODEL_PATH))
    data = model.createData()
    q = _pin_q(qpos)
    q[7:] = q_nom[7:]
    tau_fext = _fext_rnea(model, data, q, F)
    assert np.max(np.abs(tau_fext[:6])) < 1e-6
    # and with J^T F (LOCAL_WORLD_ALIGNED linear rows)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    JtF = sum(pin.getFrameJacobian(model, data, model.getFrameId(c),
                                   pin.LOCAL_WORLD_ALIGNED)[:3].T @ F[i]
              for i, c in enumerate(CONTACTS))
    g = pin.rnea(model, data, q, np.zeros(NV), np.zeros(NV))
    assert np.max(np.abs(g[:6] - JtF[:6])) < 1e-6
    # whole-body statics in the world: net force and net moment about the CoM vanish
    com = pin.centerOfMass(model, data, q)
    p = np.array([data.oMf[model.getFrameId(c)].translation for c in CONTACTS])
    assert np.allclose(F.sum(axis=0), [0.0, 0.0, TOTAL_MASS * G], atol=1e-6)
    assert np.max(np.abs(np.cross(p - com, F).sum(axis=0))) < 1e-6
    assert plan.residuals["balance"] < 1e-6


@pytest.mark.parametrize("rpy", TILTS[:4])
def test_balance_and_tau_agree_with_mujoco(sb, q_nom, rpy):
    """The plant's own model: MuJoCo gravity minus the site Jacobians' J^T F."""
    qpos = _qpos(q_nom, rpy)
    qpos[7:] = q_nom[7:]
    plan = sb.plan(_state(qpos))
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)  # qvel = 0: qfrc_bias is the gravity force
    JtF = np.zeros(m.nv)
    for i, c in enumerate(CONTACTS):
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, None, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c))
        JtF += jacp.T @ plan.forces[0, i]
    resid = d.qfrc_bias - JtF
    assert np.max(np.abs(resid[:6])) < 1e-6
    assert np.allclose(plan.tau[0], resid[6:], atol=1e-6)


@pytest.mark.parametrize("rpy", TILTS[:3] + [ROLL_FRICTION_ACTIVE])
def test_tau_is_rnea_joint_rows_minus_JtF(sb, q_nom, rpy):
    qpos = _qpos(q_nom, rpy, shift=(-0.1, 0.05, 0.0))
    plan = sb.plan(_state(qpos))
    model = pin.buildModelFromMJCF(str(MODEL_PATH))
    data = model.createData()
    q = _pin_q(qpos)
    g = pin.rnea(model, data, q, np.zeros(NV), np.zeros(NV))
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    JtF = sum(pin.getFrameJacobian(model, data, model.getFrameId(c),
                                   pin.LOCAL_WORLD_ALIGNED)[:3].T @ plan.forces[0, i]
              for i, c in enumerate(CONTACTS))
    assert plan.tau.shape == (TAU_ROWS, NJ)
    for row in plan.tau:
        assert np.max(np.abs(row - (g[6:] - JtF[6:]))) < 1e-9
    assert np.max(np.abs(plan.tau[0] - _fext_rnea(model, data, q, plan.forces[0])[6:])) < 1e-9


# ----------------------------------------------------------------------------- bounds
@pytest.mark.parametrize("rpy", TILTS + [ROLL_FRICTION_ACTIVE, PITCH_NORMAL_ACTIVE])
def test_friction_and_normal_force_bounds_hold(sb, q_nom, rpy):
    plan = sb.plan(_state(_qpos(q_nom, rpy)))
    assert sb.last.solved
    F = plan.forces[0]
    a = CFG.mu / np.sqrt(2.0)
    tol = 1e-7
    assert np.all(np.abs(F[:, 0]) <= a * F[:, 2] + tol)
    assert np.all(np.abs(F[:, 1]) <= a * F[:, 2] + tol)
    assert np.all(np.linalg.norm(F[:, :2], axis=1) <= CFG.mu * F[:, 2] + tol)  # true cone
    assert np.all(F[:, 2] >= CFG.min_normal_force - tol)
    assert plan.margins["friction"] >= -tol and plan.margins["normal_force"] >= -tol
    fric = np.min(a * F[:, 2:3] - np.abs(F[:, :2]))
    assert plan.margins["friction"] == pytest.approx(fric, abs=1e-12)
    assert plan.margins["normal_force"] == pytest.approx(F[:, 2].min() - CFG.min_normal_force,
                                                         abs=1e-12)


def test_bounds_become_active_near_the_support_edge(sb, q_nom):
    """Near the edge of feasibility the bounds bind (so they are really imposed)."""
    plan = sb.plan(_state(_qpos(q_nom, ROLL_FRICTION_ACTIVE)))
    assert sb.last.solved and abs(plan.margins["friction"]) < 1e-6
    plan = sb.plan(_state(_qpos(q_nom, PITCH_NORMAL_ACTIVE)))
    assert sb.last.solved and abs(plan.margins["normal_force"]) < 1e-6


def test_friction_rows_are_the_inscribed_pyramid(sb, q_nom):
    _, _, A, l, u = sb.qp_matrices(_pin_q(q_nom))
    rng = np.random.default_rng(0)
    a = CFG.mu / np.sqrt(2.0)
    rows = slice(6, 6 + 4 * NC)
    for _ in range(200):
        F = rng.normal(size=(NC, 3)) * [20.0, 20.0, 30.0] + [0.0, 0.0, 40.0]
        Ax = (A @ (F.reshape(-1) / sb.weight))[rows]
        inside = bool(np.all(np.abs(F[:, :2]) <= a * F[:, 2:3]))
        assert inside == bool(np.all((Ax >= l[rows]) & (Ax <= u[rows])))


# ----------------------------------------------------------------------------- plan
def test_plan_fields_and_round_trip(sb, q_nom):
    qpos = _qpos(q_nom, (0.02, -0.03, 1.2), shift=(0.4, 0.1, -0.005))
    v = np.linspace(-0.1, 0.1, NV)
    state = State(seq=7, t_ns=1_234_000_000, q=qpos, v=v, fell=False)
    plan = sb.plan(state)
    plan.check()
    back = Plan.decode(plan.encode())
    for name in ("knots_s", "q", "v", "tau", "forces", "contact"):
        assert np.array_equal(getattr(back, name), getattr(plan, name)), name
    for name in ("seq", "t_ns", "mode", "backend", "timing_ms", "residuals", "margins"):
        assert getattr(back, name) == getattr(plan, name), name
    n = round(CFG.horizon_s / CFG.dt_s)
    assert (plan.seq, plan.t_ns, plan.mode, plan.backend) == (0, state.t_ns, "static", "osqp")
    assert np.allclose(plan.knots_s, np.arange(n + 1) * CFG.dt_s, atol=1e-15)
    assert plan.q.shape == (n + 1, NV) and plan.forces.shape == (n, NC, 3)
    q_planner, _ = mujoco_to_planner(qpos, v)
    assert np.allclose(plan.q[:, :6], q_planner[:6], atol=1e-12)
    assert np.allclose(plan.q[:, 3:6], [0.02, -0.03, 1.2], atol=1e-12)
    assert np.array_equal(plan.q[:, 6:], np.tile(q_nom[7:], (n + 1, 1)))
    assert not plan.v.any()
    assert np.array_equal(plan.contact, np.ones((n, NC)))
    assert np.array_equal(plan.forces, np.tile(sb.last.forces, (n, 1, 1)))
    assert set(plan.timing_ms) == {"qp_data", "qp_step", "line_search", "total"}
    assert plan.timing_ms["line_search"] == 0.0
    assert plan.timing_ms["total"] >= plan.timing_ms["qp_data"] + plan.timing_ms["qp_step"]
    assert {"primal", "dual"} <= set(plan.residuals)
    assert max(plan.residuals["primal"], plan.residuals["dual"]) < 1e-6
    assert set(plan.margins) == {"friction", "torque", "joint_position", "normal_force"}
    assert plan.margins["torque"] == pytest.approx(np.min(TORQUE_LIMIT - np.abs(plan.tau[0])))
    assert plan.margins["joint_position"] == pytest.approx(
        min(np.min(q_nom[7:] - POSITION_LOWER), np.min(POSITION_UPPER - q_nom[7:])))
    assert plan.margins["torque"] > 0 and plan.margins["joint_position"] > 0


def test_plan_is_fast(sb, q_nom):
    states = [_state(_qpos(q_nom, (0.01 * np.sin(i), 0.01 * np.cos(i), 0.1 * i)))
              for i in range(200)]
    sb.plan(states[0])
    times = []
    for s in states:
        t0 = time.perf_counter()
        sb.plan(s)
        times.append(time.perf_counter() - t0)
        assert sb.last.solved
    assert statistics.median(times) < 2e-3


# ----------------------------------------------------------------------------- QP update
def test_qp_pattern_is_fixed(sb, q_nom):
    """Same sparsity at every configuration (explicit zeros of the balance block kept)."""
    A0 = sb.qp_matrices(_pin_q(q_nom))[2]
    assert A0.shape == (N_ROWS, 3 * NC) and A0.nnz == 6 * 12 + 8 * NC + NC
    for rpy in TILTS[1:]:
        A = sb.qp_matrices(_pin_q(_qpos(q_nom, rpy)))[2]
        assert np.array_equal(A.indices, A0.indices) and np.array_equal(A.indptr, A0.indptr)


def test_updated_qp_equals_fresh_qp(q_nom):
    sb = StaticBalance(CFG)
    sequence = [(0.04, 0.0, 0.0), (0.0, 0.3, 0.0), (-0.05, 0.05, 1.0), ROLL_FRICTION_ACTIVE,
                (0.02, -0.06, -0.4)]
    for rpy in sequence:  # includes an infeasible one in between
        q = sb.pinocchio_q(_qpos(q_nom, rpy))
        upd = sb.solve(q)
        P, qv, A, l, u = sb.qp_matrices(q)
        fresh = osqp.OSQP()
        fresh.setup(P, qv, A, l, u, **OSQP_SETTINGS)
        res = fresh.solve(raise_error=False)
        assert upd.status == res.info.status
        if upd.solved:
            assert np.max(np.abs(upd.forces.reshape(-1) - res.x * sb.weight)) < 1e-6
    # independent of OSQP: with no inequality active the solution is the minimum-norm
    # correction of F_even onto the balance equations
    q = sb.pinocchio_q(_qpos(q_nom, (0.02, -0.06, -0.4)))
    _, _, A, l, _ = sb.qp_matrices(q)
    Aeq, beq = A.toarray()[:6], l[:6] * sb.weight   # A F = W l on the balance rows
    f0 = sb.f_even.reshape(-1)
    f_star = f0 + Aeq.T @ np.linalg.solve(Aeq @ Aeq.T, beq - Aeq @ f0)
    assert np.max(np.abs(sb.last.forces.reshape(-1) - f_star)) < 1e-6


# ----------------------------------------------------------------------------- infeasible
def test_infeasible_configuration_reports_status(sb, q_nom):
    # base pitched 0.3 rad: the CoM (0.66 m above the soles) moves ~0.2 m ahead of the toes
    qpos = _qpos(q_nom, (0.0, 0.3, 0.0), shift=(0.5, 0.0, 0.0))
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c) for c in CONTACTS]
    assert d.subtree_com[0][0] > np.max(d.site_xpos[sites, 0]) + 0.1   # outside the feet
    plan = sb.plan(_state(qpos))
    assert not sb.last.solved and "infeasible" in sb.last.status
    Plan.decode(plan.encode())
    assert np.all(np.isfinite(plan.forces)) and np.all(np.isfinite(plan.tau))
    assert plan.residuals["balance"] > 1.0          # the plan's forces do not balance
    # recovers on the next feasible state
    plan = sb.plan(_state(_qpos(q_nom, (0.01, 0.02, 0.0))))
    assert sb.last.solved and plan.residuals["balance"] < 1e-6


# ----------------------------------------------------------------------------- closed loop
def _closed_loop(feed_forward: bool, duration_s: float = 2.0):
    """MuJoCo alone: PD of the actuators at 1 kHz, static-balance plan every 10 ms."""
    kp, kd = 50.0, 2.0
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    assert m.opt.timestep == pytest.approx(5e-5)
    # actuator force = gain * ctrl + bias1 * q + bias2 * qd with bias = (-kp, -kd): the PD law
    # tau_ff + kp (q_des - q) + kd (qd_des - qd) needs ctrl = (tau_ff + kp q_des + kd qd_des) / gain
    assert np.allclose(m.actuator_biasprm[:, 1], -kp) and np.allclose(m.actuator_biasprm[:, 2], -kd)
    gain = m.actuator_gainprm[:, 0].copy()
    sb = StaticBalance(CFG)
    q0 = nominal_qpos(CFG.stance)
    d.qpos[:] = q0
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    z0 = float(d.qpos[2])
    sub = int(round(1e-3 / m.opt.timestep))
    qd_des = np.zeros(NJ)
    unsolved = 0
    for ms in range(int(round(duration_s * 1e3))):
        if ms % 10 == 0:
            plan = sb.plan(State(seq=0, t_ns=int(round(d.time * 1e9)), q=d.qpos.copy(),
                                 v=d.qvel.copy(), fell=False))
            unsolved += not sb.last.solved
            q_des = plan.q[0, 6:]
            tau_ff = plan.tau[0] if feed_forward else np.zeros(NJ)
        d.ctrl[:] = (tau_ff + kp * q_des + kd * qd_des) / gain
        for _ in range(sub):
            mujoco.mj_step(m, d)
    tilt = float(np.arccos(np.clip(d.xmat[1].reshape(3, 3)[2, 2], -1.0, 1.0)))
    return z0, float(d.qpos[2]), tilt, unsolved


@pytest.mark.slow
def test_closed_loop_mujoco_stays_up():
    t0 = time.perf_counter()
    z0, z, tilt, unsolved = _closed_loop(feed_forward=True)
    wall = time.perf_counter() - t0
    assert unsolved == 0
    assert abs(z - z0) < 0.02, (z0, z)
    assert tilt < 0.05, tilt
    assert wall < 45.0


@pytest.mark.slow
def test_closed_loop_without_feed_forward_falls():
    """Control: the PD alone (tau_ff = 0) does not hold the stance, so the test above relies
    on the static-balance torques."""
    z0, z, tilt, _ = _closed_loop(feed_forward=False)
    assert abs(z - z0) > 0.02 or tilt > 0.05
