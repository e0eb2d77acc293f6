"""Static balance (services/planner/static_balance.py): base PD, force QPs, torques, plan, loop."""
from __future__ import annotations

import statistics
import time

import mujoco
import numpy as np
import osqp
import pinocchio as pin
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from shared.config import load_stack_config
from shared.messages import Plan, State
from shared.robot import MODEL_PATH
from shared.robot.conventions import mujoco_to_planner, quat_to_rot, rot_to_quat, rpy_to_rot
from shared.robot.layout import (CONTACTS, NC, NJ, NV, POSITION_LOWER, POSITION_UPPER,
                                 TORQUE_LIMIT, TOTAL_MASS)
from shared.robot.stance import contact_positions, nominal_qpos
from services.planner.static_balance import (N_ROWS, N_SOFT_VARS, OSQP_SETTINGS,
                                             SOFT_OSQP_SETTINGS, TAU_ROWS, WRENCH_WEIGHT,
                                             StaticBalance)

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


def _state(qpos: np.ndarray, t_ns: int = 0, v=None) -> State:
    return State(seq=0, t_ns=t_ns, q=qpos, v=np.zeros(NV) if v is None else v, fell=False)


def _pin_q(qpos: np.ndarray) -> np.ndarray:
    """Pinocchio q of MuJoCo qpos, written out here (not through the module under test)."""
    q = np.array(qpos, dtype=float)
    q[3:7] = [qpos[4], qpos[5], qpos[6], qpos[3]]
    return q


def _perturbed(q_nom: np.ndarray, seed: int = 1):
    """A measured state off the nominal stance: base shifted, joints perturbed, moving."""
    rng = np.random.default_rng(seed)
    qpos = _qpos(q_nom, (0.0, 0.0, 0.4), shift=(0.2, -0.1, -0.004))
    qpos[7:] += rng.uniform(-0.01, 0.01, NJ)
    v = np.concatenate([[0.03, -0.05, 0.01], [0.05, -0.04, 0.02], rng.uniform(-0.2, 0.2, NJ)])
    return qpos, v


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


def _mujoco_inverse(qpos: np.ndarray, qvel: np.ndarray, qacc: np.ndarray, forces: np.ndarray):
    """MuJoCo's M qacc + bias (Coriolis, gravity) and J^T F with the site Jacobians (nv,)."""
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    mujoco.mj_forward(m, d)
    Ma = np.zeros(m.nv)
    mujoco.mj_mulM(m, d, Ma, qacc)
    JtF = np.zeros(m.nv)
    for i, c in enumerate(CONTACTS):
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, None, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c))
        JtF += jacp.T @ forces[i]
    return Ma + d.qfrc_bias, JtF


def _mujoco_qacc(qpos: np.ndarray, a_world: np.ndarray) -> np.ndarray:
    """MuJoCo qacc of a base acceleration (world-frame linear and angular), joints 0."""
    R = quat_to_rot(*qpos[3:7])
    return np.concatenate([a_world[:3], R.T @ a_world[3:], np.zeros(NJ)])


def _pd_reference(q_nom: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """The base PD law written out with MuJoCo kinematics and scipy rotations (world frame)."""
    def feet(qp):
        c = contact_positions(qp)
        d = (c[0] - c[1]) + (c[2] - c[3])
        return c.mean(axis=0), np.arctan2(d[1], d[0])
    c0, yaw0 = feet(q_nom)
    assert abs(yaw0) < 1e-12
    offset = q_nom[:3] - c0                        # nominal base relative to the feet
    c, yaw = feet(qpos)
    Rz = Rotation.from_euler("z", yaw)
    e_p = c + Rz.apply(offset) - qpos[:3]
    R = Rotation.from_quat([qpos[4], qpos[5], qpos[6], qpos[3]])
    e_r = (Rz * R.inv()).as_rotvec()
    b = CFG.balance
    v_w = qvel[:3]
    w_w = R.apply(qvel[3:6])
    return np.concatenate([b.kp_position * e_p - b.kd_position * v_w,
                           b.kp_orientation * e_r - b.kd_orientation * w_w])


# ----------------------------------------------------------------------------- gravity balance
# solve(q) without acceleration: the static QP at the nominal joints (the NMPC's initial guess)
@pytest.mark.parametrize("rpy", TILTS)
def test_forces_balance_gravity(sb, q_nom, rpy):
    qpos = _qpos(q_nom, rpy, shift=(0.3, -0.2, 0.01))
    r = sb.solve(sb.pinocchio_q(qpos))
    assert r.exact and r.solved and r.status == "solved" and r.soft_status == ""
    F = r.forces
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
    assert r.base_residual < 1e-6 and r.static_residual < 1e-6
    assert not r.a_des.any()


@pytest.mark.parametrize("rpy", TILTS[:4])
def test_balance_and_tau_agree_with_mujoco(sb, q_nom, rpy):
    """The plant's own model: MuJoCo gravity minus the site Jacobians' J^T F."""
    qpos = _qpos(q_nom, rpy)
    r = sb.solve(sb.pinocchio_q(qpos))
    bias, JtF = _mujoco_inverse(qpos, np.zeros(NV), np.zeros(NV), r.forces)
    resid = bias - JtF
    assert np.max(np.abs(resid[:6])) < 1e-6
    assert np.allclose(r.tau, resid[6:], atol=1e-6)


# ----------------------------------------------------------------------------- feedback
def test_equilibrium_equals_gravity_balance(q_nom):
    """At the nominal stance at rest the PD asks for nothing: the plan is the static balance."""
    sb = StaticBalance(CFG)
    assert np.allclose(sb.base_rotation, np.eye(3), atol=1e-12)
    # the nominal stance anywhere on the floor, any heading: the error is relative to the feet
    for shift, yaw in (((0.0, 0.0, 0.0), 0.0), ((0.7, -0.3, 0.0), 1.1), ((-2.0, 1.0, 0.0), -2.9)):
        qpos = _qpos(q_nom, (0.0, 0.0, yaw))
        qpos[:3] = np.array(shift) + rpy_to_rot(np.array([0.0, 0.0, yaw])) @ q_nom[:3]
        assert np.max(np.abs(sb.base_error(qpos))) < 1e-12
        plan = sb.plan(_state(qpos))
        fb = sb.last
        assert np.max(np.abs(fb.a_des)) < 1e-10
        static = sb.solve(sb.pinocchio_q(qpos))          # a = 0, nominal joints
        assert fb.exact and static.exact
        assert np.allclose(fb.forces, static.forces, atol=1e-9)
        assert np.allclose(plan.tau[0], static.tau, atol=1e-9)
        assert plan.residuals["balance"] < 1e-6 and plan.residuals["base_wrench"] < 1e-6
    plan = sb.plan(_state(q_nom))
    assert np.allclose(plan.forces[0], sb.nominal.forces, atol=1e-9)
    assert np.allclose(plan.tau[0], sb.nominal.tau, atol=1e-9)


def test_desired_acceleration_is_the_pd_law(sb, q_nom):
    """a_des = Kp e - Kd v with e the base pose error to the feet (measured joints)."""
    qpos, v = _perturbed(q_nom)
    sb.plan(_state(qpos, v=v))
    a_ref = _pd_reference(q_nom, qpos, v)
    assert np.max(np.abs(a_ref)) > 0.1
    assert np.max(np.abs(sb.last.a_des - a_ref)) < 1e-9


def test_forces_balance_the_desired_wrench(sb, q_nom):
    """Measured joints and velocity, a = [a_des, 0]: base rows of MuJoCo's M a + bias are
    delivered exactly by J^T F, and tau is the rest (independent of Pinocchio)."""
    qpos, v = _perturbed(q_nom)
    plan = sb.plan(_state(qpos, v=v))
    r = sb.last
    assert r.exact and np.max(np.abs(r.a_des)) > 0.1        # the PD is really asking
    inv, JtF = _mujoco_inverse(qpos, v, _mujoco_qacc(qpos, r.a_des), r.forces)
    assert np.max(np.abs(inv[:6] - JtF[:6])) < 1e-6
    assert np.allclose(plan.tau[0], inv[6:] - JtF[6:], atol=1e-6)
    assert plan.residuals["base_wrench"] < 1e-6
    # the gravity-balance residual is the wrench that accelerates the base (not zero)
    assert plan.residuals["balance"] > 1.0
    static, _ = _mujoco_inverse(qpos, np.zeros(NV), np.zeros(NV), r.forces)
    resid = static[:6] - JtF[:6]           # MuJoCo: linear rows world frame, angular base frame
    resid[:3] = quat_to_rot(*qpos[3:7]).T @ resid[:3]        # the plan's: base frame
    assert plan.residuals["balance"] == pytest.approx(np.max(np.abs(resid)), abs=1e-6)
    # the inverse dynamics are at the measured joints, not at the nominal ones
    q_nominal_joints = sb.pinocchio_q(qpos)
    assert np.max(np.abs(q_nominal_joints[7:] - qpos[7:])) > 0.005
    other = sb.solve(q_nominal_joints, sb.measured(_state(qpos, v=v))[1], feedback=True)
    assert np.max(np.abs(other.tau - plan.tau[0])) > 0.1


@pytest.mark.parametrize("rpy", TILTS[:3] + [ROLL_FRICTION_ACTIVE])
def test_tau_is_rnea_joint_rows_minus_JtF(sb, q_nom, rpy):
    qpos, v = _perturbed(q_nom)
    qpos[3:7] = rot_to_quat(rpy_to_rot(np.array(rpy)) @ quat_to_rot(*qpos[3:7]))
    plan = sb.plan(_state(qpos, v=v))
    model = pin.buildModelFromMJCF(str(MODEL_PATH))
    data = model.createData()
    q = _pin_q(qpos)
    R = quat_to_rot(*qpos[3:7])
    vl, wl = R.T @ v[:3], v[3:6]
    vp = np.concatenate([vl, wl, v[6:]])
    a_w = sb.last.a_des
    a = np.zeros(NV)
    a[:3] = R.T @ a_w[:3] - np.cross(wl, vl)        # Pinocchio's spatial acceleration
    a[3:6] = R.T @ a_w[3:]
    g = pin.rnea(model, data, q, vp, a)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    JtF = sum(pin.getFrameJacobian(model, data, model.getFrameId(c),
                                   pin.LOCAL_WORLD_ALIGNED)[:3].T @ plan.forces[0, i]
              for i, c in enumerate(CONTACTS))
    assert plan.tau.shape == (TAU_ROWS, NJ)
    for row in plan.tau:
        assert np.max(np.abs(row - (g[6:] - JtF[6:]))) < 1e-9
    assert plan.residuals["base_wrench"] == pytest.approx(np.max(np.abs(g[:6] - JtF[:6])),
                                                          abs=1e-9)


# ----------------------------------------------------------------------------- bounds
@pytest.mark.parametrize("feedback", [False, True])
@pytest.mark.parametrize("rpy", TILTS + [ROLL_FRICTION_ACTIVE, PITCH_NORMAL_ACTIVE])
def test_friction_and_normal_force_bounds_hold(sb, q_nom, rpy, feedback):
    """Gravity balance (solve) and the feedback plan (tilted feet: a large PD demand)."""
    qpos = _qpos(q_nom, rpy)
    if feedback:
        plan = sb.plan(_state(qpos))
        F, margins = plan.forces[0], plan.margins
    else:
        F = sb.solve(sb.pinocchio_q(qpos)).forces
        margins = sb.margins(F, sb.last.tau)
    assert sb.last.solved
    a = CFG.mu / np.sqrt(2.0)
    tol = 1e-7
    assert np.all(np.abs(F[:, 0]) <= a * F[:, 2] + tol)
    assert np.all(np.abs(F[:, 1]) <= a * F[:, 2] + tol)
    assert np.all(np.linalg.norm(F[:, :2], axis=1) <= CFG.mu * F[:, 2] + tol)  # true cone
    assert np.all(F[:, 2] >= CFG.min_normal_force - tol)
    assert margins["friction"] >= -tol and margins["normal_force"] >= -tol
    fric = np.min(a * F[:, 2:3] - np.abs(F[:, :2]))
    assert margins["friction"] == pytest.approx(fric, abs=1e-12)
    assert margins["normal_force"] == pytest.approx(F[:, 2].min() - CFG.min_normal_force,
                                                    abs=1e-12)


def test_bounds_become_active_near_the_support_edge(sb, q_nom):
    """Near the edge of feasibility the bounds bind (so they are really imposed)."""
    r = sb.solve(sb.pinocchio_q(_qpos(q_nom, ROLL_FRICTION_ACTIVE)))
    assert r.exact and abs(sb.margins(r.forces, r.tau)["friction"]) < 1e-6
    r = sb.solve(sb.pinocchio_q(_qpos(q_nom, PITCH_NORMAL_ACTIVE)))
    assert r.exact and abs(sb.margins(r.forces, r.tau)["normal_force"]) < 1e-6


def test_friction_rows_are_the_inscribed_pyramid(sb, q_nom):
    _, _, A, l, u = sb.qp_matrices(_pin_q(q_nom))
    _, _, As, ls, us = sb.soft_qp_matrices(_pin_q(q_nom))
    assert np.array_equal(As.toarray()[:, :3 * NC], A.toarray())
    assert np.array_equal(ls, l) and np.array_equal(us, u)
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
    assert np.array_equal(plan.q[:, 6:], np.tile(q_nom[7:], (n + 1, 1)))   # q_des = stance
    assert not plan.v.any()                                                # v_des = 0
    assert np.array_equal(plan.contact, np.ones((n, NC)))
    assert np.array_equal(plan.forces, np.tile(sb.last.forces, (n, 1, 1)))
    assert set(plan.timing_ms) == {"qp_data", "qp_step", "line_search", "total"}
    assert plan.timing_ms["line_search"] == 0.0
    assert plan.timing_ms["total"] >= plan.timing_ms["qp_data"] + plan.timing_ms["qp_step"]
    assert set(plan.residuals) == {"primal", "dual", "balance", "base_wrench"}
    assert max(plan.residuals["primal"], plan.residuals["dual"]) < 1e-6
    assert set(plan.margins) == {"friction", "torque", "joint_position", "normal_force"}
    assert plan.margins["torque"] == pytest.approx(np.min(TORQUE_LIMIT - np.abs(plan.tau[0])))
    assert plan.margins["joint_position"] == pytest.approx(
        min(np.min(q_nom[7:] - POSITION_LOWER), np.min(POSITION_UPPER - q_nom[7:])))
    assert plan.margins["torque"] > 0 and plan.margins["joint_position"] > 0


def test_plan_is_fast(sb, q_nom):
    rng = np.random.default_rng(3)
    states = []
    for i in range(200):
        qpos = _qpos(q_nom, (0.01 * np.sin(i), 0.01 * np.cos(i), 0.1 * i))
        qpos[7:] += rng.uniform(-0.01, 0.01, NJ)
        states.append(_state(qpos, v=rng.uniform(-0.05, 0.05, NV)))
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
    S0 = sb.soft_qp_matrices(_pin_q(q_nom))[2]
    assert A0.shape == (N_ROWS, 3 * NC) and A0.nnz == 6 * 12 + 8 * NC + NC
    assert S0.shape == (N_ROWS, N_SOFT_VARS) and S0.nnz == A0.nnz + 6
    assert np.array_equal(S0.toarray()[:6, 3 * NC:], -np.eye(6))
    assert not S0.toarray()[6:, 3 * NC:].any()
    qpos, v = _perturbed(q_nom)
    for rpy in TILTS[1:]:
        A = sb.qp_matrices(_pin_q(_qpos(q_nom, rpy)))[2]
        assert np.array_equal(A.indices, A0.indices) and np.array_equal(A.indptr, A0.indptr)
    q, vp = sb.measured(_state(qpos, v=v))
    for M, M0 in ((sb.qp_matrices(q, vp, np.ones(6))[2], A0),
                  (sb.soft_qp_matrices(q, vp, np.ones(6))[2], S0)):
        assert np.array_equal(M.indices, M0.indices) and np.array_equal(M.indptr, M0.indptr)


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
        if upd.exact:
            assert np.max(np.abs(upd.forces.reshape(-1) - res.x * sb.weight)) < 1e-6
        else:   # the soft fallback equals a fresh soft QP
            fresh = osqp.OSQP()
            fresh.setup(*sb.soft_qp_matrices(q), **SOFT_OSQP_SETTINGS)
            res = fresh.solve(raise_error=False)
            assert upd.soft_status == res.info.status == "solved"
            assert np.max(np.abs(upd.forces.reshape(-1) - res.x[:3 * NC] * sb.weight)) < 1e-5
    # independent of OSQP: with no inequality active the solution is the minimum-norm
    # correction of F_even onto the balance equations
    q = sb.pinocchio_q(_qpos(q_nom, (0.02, -0.06, -0.4)))
    _, _, A, l, _ = sb.qp_matrices(q)
    Aeq, beq = A.toarray()[:6], l[:6] * sb.weight   # A F = W l on the balance rows
    f0 = sb.f_even.reshape(-1)
    f_star = f0 + Aeq.T @ np.linalg.solve(Aeq @ Aeq.T, beq - Aeq @ f0)
    assert np.max(np.abs(sb.last.forces.reshape(-1) - f_star)) < 1e-6


# ----------------------------------------------------------------------------- infeasible
def _soft_objective(sb, F: np.ndarray, Ab: np.ndarray, b: np.ndarray) -> float:
    """Soft QP objective in newtons (x W^2): even loading + weighted base-wrench error."""
    s = Ab @ F - b
    return 0.5 * np.sum((F - sb.f_even.reshape(-1)) ** 2) + 0.5 * WRENCH_WEIGHT * np.sum(s * s)


def _independent_soft_optimum(sb, Ab, b):
    """The soft QP solved by scipy (SLSQP) under the same friction and normal-force bounds."""
    a = CFG.mu / np.sqrt(2.0)
    cons = []
    for c in range(NC):
        for k in (0, 1):
            for sgn in (1.0, -1.0):
                cons.append({"type": "ineq", "fun": lambda F, c=c, k=k, s=sgn:
                             a * F[3 * c + 2] - s * F[3 * c + k]})
        cons.append({"type": "ineq", "fun": lambda F, c=c: F[3 * c + 2] - CFG.min_normal_force})
    scale = sb.weight ** 2
    res = minimize(lambda F: _soft_objective(sb, F, Ab, b) / scale, sb.f_even.reshape(-1),
                   jac=lambda F: (F - sb.f_even.reshape(-1)
                                  + WRENCH_WEIGHT * Ab.T @ (Ab @ F - b)) / scale,
                   constraints=cons, method="SLSQP", options={"ftol": 1e-15, "maxiter": 1000})
    return res.x


def test_infeasible_configuration_gives_closest_feasible_forces(sb, q_nom):
    """Premise changed: the base wrench is soft, so an infeasible state still gets forces."""
    # base pitched 0.3 rad: the CoM (0.66 m above the soles) moves ~0.2 m ahead of the toes
    qpos = _qpos(q_nom, (0.0, 0.3, 0.0), shift=(0.5, 0.0, 0.0))
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c) for c in CONTACTS]
    assert d.subtree_com[0][0] > np.max(d.site_xpos[sites, 0]) + 0.1   # outside the feet
    for r in (sb.solve(sb.pinocchio_q(qpos)), None):
        if r is None:
            plan = sb.plan(_state(qpos))
            r = sb.last
            Plan.decode(plan.encode())
            assert np.all(np.isfinite(plan.forces)) and np.all(np.isfinite(plan.tau))
            assert plan.residuals["balance"] > 1.0          # the forces do not balance
            assert plan.residuals["base_wrench"] > 1.0
        assert not r.exact and "infeasible" in r.status
        assert r.solved and r.soft_status == "solved"
        assert r.base_residual > 1.0
        # the closest feasible forces: same optimum as an independent solver (the joints of
        # qpos are the nominal ones, so both calls have the same contact Jacobians)
        Ab = sb.qp_matrices(sb.pinocchio_q(qpos))[2].toarray()[:6]
        b = r.wrench
        F_ref = _independent_soft_optimum(sb, Ab, b)
        f = r.forces.reshape(-1)
        J_osqp, J_ref = _soft_objective(sb, f, Ab, b), _soft_objective(sb, F_ref, Ab, b)
        assert J_osqp <= J_ref * (1 + 1e-6) + 1e-6
        assert np.max(np.abs(f - F_ref)) < 1e-2 * sb.weight
        assert J_osqp < _soft_objective(sb, sb.f_even.reshape(-1), Ab, b)
    # recovers on the next feasible state
    r = sb.solve(sb.pinocchio_q(_qpos(q_nom, (0.01, 0.02, 0.0))))
    assert r.exact and r.base_residual < 1e-6


def test_unreachable_acceleration_uses_the_bounds(sb, q_nom):
    """A lateral acceleration beyond the support polygon: the soft QP delivers what the
    friction pyramid and normal-force bounds allow, in the same direction."""
    q = sb.pinocchio_q(q_nom)
    r = sb.solve(q, a_base=np.array([0.0, 3.0, 0.0, 0.0, 0.0, 0.0]))
    assert not r.exact and r.solved
    F = r.forces
    assert np.all(F[:, 2] >= CFG.min_normal_force - 1e-7)
    assert F[:, 1].sum() > 0.3 * TOTAL_MASS * 3.0                  # pushes the right way
    assert min(F[0, 2], F[1, 2]) < CFG.min_normal_force + 1e-3      # a foot unloaded
    r2 = sb.solve(q, a_base=np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0]))
    assert r2.exact and r2.base_residual < 1e-6


# ----------------------------------------------------------------------------- closed loop
def _closed_loop(feed_forward: bool, duration_s: float = 2.0, push=None):
    """MuJoCo alone: PD of the actuators at 1 kHz, static-balance plan every 10 ms.

    push: (t_start [s], force (3,) world [N], duration [s]) on the base body (xfrc_applied).
    """
    kp, kd = 50.0, 2.0
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    assert m.opt.timestep == pytest.approx(5e-5)
    # actuator force = gain * ctrl + bias1 * q + bias2 * qd with bias = (-kp, -kd): the PD law
    # tau_ff + kp (q_des - q) + kd (qd_des - qd) needs ctrl = (tau_ff + kp q_des + kd qd_des) / gain
    assert np.allclose(m.actuator_biasprm[:, 1], -kp) and np.allclose(m.actuator_biasprm[:, 2], -kd)
    gain = m.actuator_gainprm[:, 0].copy()
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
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
            if push is not None:
                t0, force, dur = push
                d.xfrc_applied[base, :3] = force if t0 <= d.time < t0 + dur else 0.0
            mujoco.mj_step(m, d)
    tilt = float(np.arccos(np.clip(d.xmat[base].reshape(3, 3)[2, 2], -1.0, 1.0)))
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


@pytest.mark.slow
@pytest.mark.parametrize("force", [(0.0, 20.0, 0.0), (20.0, 0.0, 0.0)], ids=["lateral", "forward"])
def test_closed_loop_survives_a_push(force):
    """20 N on the base for 0.1 s (lateral, forward): upright 2 s after the push."""
    t_push, dur = 0.5, 0.1
    z0, z, tilt, unsolved = _closed_loop(True, t_push + dur + 2.0, (t_push, np.array(force), dur))
    assert unsolved == 0
    assert abs(z - z0) < 0.03, (z0, z)
    assert tilt < 0.1, tilt


def test_a_foot_out_of_support_gets_no_force_and_the_damping_only_pd_has_no_position_term(sb, q_nom):
    """support: the contacts of a foot in the air carry exactly zero force (the exact QP or, when
    the other foot's line cannot carry the wrench, the soft one); hold_position=False: the base PD
    damps the velocity only (a displaced base at rest asks for no acceleration)."""
    q = sb.pinocchio_q(q_nom)
    support = np.array([True, True, False, False])          # the right foot's toe and heel in the air
    r = sb.solve(q, feedback=True, support=support)
    assert r.solved
    assert (r.forces[2:] == 0.0).all()
    assert r.forces[:2, 2].sum() > 0.5 * sb.weight           # the left foot carries the robot
    q_off = q.copy()
    q_off[7 + 2] += 0.15                 # both hip pitches: the feet move under the base, which is
    q_off[7 + 11] += 0.15                # then off its reference over them (the robot at rest)
    held = sb.solve(q_off, feedback=True)
    damped = sb.solve(q_off, feedback=True, hold_position=False)
    assert np.abs(held.a_des[:2]).max() > 0.5
    assert np.abs(damped.a_des[:3]).max() < 1e-9
    assert np.allclose(damped.a_des[3:], held.a_des[3:])     # the orientation term stays
