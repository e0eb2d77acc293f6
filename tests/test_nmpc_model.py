"""CasADi robot model of the NMPC (services/planner/nmpc/model.py) against Pinocchio and finite differences.

Random states: 20 seeded states, base anywhere with |pitch| <= 1.2 rad (away from the Euler ZYX
singularity), joints uniformly within their limits, random planner velocities and accelerations.
"""
from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest

from services.planner.nmpc.model import (CasadiRobot, euler_rate_map_np, pinocchio_to_planner,
                                         planner_to_pinocchio, to_planner)
from shared.robot import conventions
from shared.robot.layout import CONTACTS, FEET, NV, POSITION_LOWER, POSITION_UPPER

HANDS = ("left_hand", "right_hand")
FRAMES = CONTACTS + FEET + HANDS + ("base",)
N_STATES = 20


def _random_states(n: int = N_STATES, seed: int = 20240607):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = rng.uniform(-1.0, 1.0, 3) + np.array([0.0, 0.0, 0.6])
        theta = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)])
        qj = rng.uniform(POSITION_LOWER, POSITION_UPPER)
        q = np.concatenate([p, theta, qj])
        v = np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 2.0, 3), rng.normal(0, 3.0, NV - 6)])
        vdot = np.concatenate([rng.normal(0, 5.0, 3), rng.normal(0, 10.0, 3), rng.normal(0, 30.0, NV - 6)])
        out.append((q, v, vdot))
    return out


STATES = _random_states()


@pytest.fixture(scope="module")
def robot() -> CasadiRobot:
    return CasadiRobot()


@pytest.fixture(scope="module")
def pin_data(robot):
    return robot.model.createData()


def _np(x) -> np.ndarray:
    return np.array(x, dtype=float)


def _rk4_planner(robot: CasadiRobot, q, v, vdot, t: float, steps: int = 4):
    """Integrate q_dot = B(Theta) v, v_dot = vdot (constant) from 0 to t (t may be negative)."""
    def qdot(q_, v_):
        return _np(robot.B(q_[3:6])) @ v_
    dt = t / steps
    q, v = q.copy(), v.copy()
    for _ in range(steps):
        k1 = qdot(q, v)
        k2 = qdot(q + 0.5 * dt * k1, v + 0.5 * dt * vdot)
        k3 = qdot(q + 0.5 * dt * k2, v + 0.5 * dt * vdot)
        k4 = qdot(q + dt * k3, v + dt * vdot)
        q = q + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        v = v + dt * vdot
    return q, v


# ------------------------------------------------------------------------------------- conventions
def test_planner_to_pinocchio_velocity_and_acceleration_are_time_derivatives(robot):
    """v_pin = Pinocchio's velocity of the planner trajectory; a_pin = d(v_pin)/dt (central differences)."""
    m = robot.model
    h = 1e-4
    for q, v, vdot in STATES:
        q_pin, v_pin, a_pin = planner_to_pinocchio(q, v, vdot)
        qm, vm = _rk4_planner(robot, q, v, vdot, -h)
        qp, vp = _rk4_planner(robot, q, v, vdot, +h)
        qm_pin, vm_pin = planner_to_pinocchio(qm, vm)
        qp_pin, vp_pin = planner_to_pinocchio(qp, vp)
        v_fd = pin.difference(m, qm_pin, qp_pin) / (2 * h)
        a_fd = (vp_pin - vm_pin) / (2 * h)
        np.testing.assert_allclose(v_fd, v_pin, atol=1e-6 * (1 + np.abs(v_pin).max()))
        np.testing.assert_allclose(a_fd, a_pin, atol=1e-6 * (1 + np.abs(a_pin).max()))
        # round trip and the CasADi velocity map
        q_back, v_back = pinocchio_to_planner(q_pin, v_pin)
        np.testing.assert_allclose(q_back, q, atol=1e-12)
        np.testing.assert_allclose(v_back, v, atol=1e-12)
        np.testing.assert_allclose(_np(robot.velocity_to_pinocchio(q[3:6])) @ v, v_pin, atol=1e-12)


def test_to_planner_inverts_planner_to_mujoco():
    for q, v, _ in STATES[:5]:
        qpos, qvel = conventions.planner_to_mujoco(q, v)
        q2, v2 = to_planner(qpos, qvel)
        np.testing.assert_allclose(q2, q, atol=1e-12)
        np.testing.assert_allclose(v2, v, atol=1e-12)


def test_B_integration_reproduces_world_angular_velocity_rotation(robot):
    """Theta_dot = rows 3:6 of B(Theta) v with constant world omega gives R(t) = exp([omega]x t) R(0)."""
    rng = np.random.default_rng(11)
    t_end, steps = 0.05, 100
    for q, _, _ in STATES:
        omega = rng.normal(0.0, 3.0, 3)
        v = np.concatenate([rng.normal(0, 1, 3), omega, rng.normal(0, 1, NV - 6)])
        B = _np(robot.B(q[3:6]))
        np.testing.assert_allclose(B[3:6, 3:6], euler_rate_map_np(q[3:6]), atol=1e-12)
        np.testing.assert_allclose(np.delete(np.delete(B, [3, 4, 5], 0), [3, 4, 5], 1), np.eye(NV - 3))
        np.testing.assert_array_equal(B[3:6, [0, 1, 2] + list(range(6, NV))], 0.0)
        np.testing.assert_array_equal(B[[0, 1, 2] + list(range(6, NV)), 3:6], 0.0)
        theta = q[3:6].copy()

        def rate(th):
            return (_np(robot.B(th)) @ v)[3:6]
        dt = t_end / steps
        for _ in range(steps):
            k1 = rate(theta)
            k2 = rate(theta + 0.5 * dt * k1)
            k3 = rate(theta + 0.5 * dt * k2)
            k4 = rate(theta + dt * k3)
            theta = theta + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        R_expected = pin.exp3(omega * t_end) @ conventions.rpy_to_rot(q[3:6])
        np.testing.assert_allclose(conventions.rpy_to_rot(theta), R_expected, atol=1e-9)


# ------------------------------------------------------------------------------------------ dynamics
def test_rnea_matches_pinocchio(robot, pin_data):
    m = robot.model
    for q, v, vdot in STATES:
        q_pin, v_pin, a_pin = planner_to_pinocchio(q, v, vdot)
        tau_ref = pin.rnea(m, pin_data, q_pin, v_pin, a_pin)
        tau = _np(robot.rnea(q, v, vdot)).ravel()
        np.testing.assert_allclose(tau, tau_ref, rtol=0, atol=1e-9)


def test_rnea_includes_armature(robot, pin_data):
    """Joint rows change by armature_i * qddot_i when only qddot_i changes by 1 (rest of rnea fixed)."""
    q, v, vdot = STATES[0]
    base = _np(robot.rnea(q, v, vdot)).ravel()
    arm = np.asarray(robot.model.armature)
    no_arm = robot.model.copy()
    no_arm.armature[:] = 0.0
    M = pin.crba(no_arm, no_arm.createData(), planner_to_pinocchio(q, v)[0])
    M = np.triu(M) + np.triu(M, 1).T
    for i in range(6, NV):
        e = np.zeros(NV)
        e[i] = 1.0
        col_no_arm = M[:, i]
        dtau = _np(robot.rnea(q, v, vdot + e)).ravel() - base
        expected = col_no_arm.copy()
        expected[i] += arm[i]
        assert arm[i] > 0.0
        np.testing.assert_allclose(dtau, expected, atol=1e-9)


def test_rnea_power_balance_with_planner_velocity(robot, pin_data):
    """d/dt (kinetic + potential energy) = (T^T tau) . v = tau . v_pin along a planner trajectory."""
    m = robot.model
    h = 1e-4

    def energy(q, v):
        q_pin, v_pin = planner_to_pinocchio(q, v)
        M = pin.crba(m, pin_data, q_pin)
        M = np.triu(M) + np.triu(M, 1).T
        return 0.5 * v_pin @ M @ v_pin + pin.computePotentialEnergy(m, pin_data, q_pin)

    for q, v, vdot in STATES:
        tau = _np(robot.rnea(q, v, vdot)).ravel()
        T = _np(robot.velocity_to_pinocchio(q[3:6]))
        power = (T.T @ tau) @ v
        dE = (energy(*_rk4_planner(robot, q, v, vdot, h)) - energy(*_rk4_planner(robot, q, v, vdot, -h))) / (2 * h)
        assert abs(dE - power) <= 1e-6 * (1 + abs(power)), (dE, power)


def test_rnea_with_contacts_matches_pinocchio_external_forces(robot, pin_data):
    """rnea_with_contacts = Pinocchio rnea with the contact forces as external forces on the feet."""
    m = robot.model
    rng = np.random.default_rng(5)
    for q, v, vdot in STATES:
        F = rng.normal(0.0, 80.0, 3 * len(CONTACTS))
        q_pin, v_pin, a_pin = planner_to_pinocchio(q, v, vdot)
        pin.framesForwardKinematics(m, pin_data, q_pin)
        fext = pin.StdVec_Force()
        for _ in range(m.njoints):
            fext.append(pin.Force.Zero())
        for k, name in enumerate(CONTACTS):
            fid = m.getFrameId(name)
            jid = m.frames[fid].parentJoint
            oMi = pin_data.oMi[jid]
            f_loc = oMi.rotation.T @ F[3 * k:3 * k + 3]
            r_loc = oMi.rotation.T @ (pin_data.oMf[fid].translation - oMi.translation)
            fext[jid] = fext[jid] + pin.Force(f_loc, np.cross(r_loc, f_loc))
        tau_ref = pin.rnea(m, pin_data, q_pin, v_pin, a_pin, fext)
        tau = _np(robot.rnea_with_contacts(q, v, vdot, F)).ravel()
        np.testing.assert_allclose(tau, tau_ref, rtol=0, atol=1e-9)


def test_rnea_jacobians_match_finite_differences(robot):
    h = 1e-5
    for q, v, vdot in STATES:
        jacs = [_np(J) for J in robot.rnea_jacobian(q, v, vdot)]
        args = [q, v, vdot]
        for which in range(3):
            fd = np.zeros((NV, NV))
            for k in range(NV):
                plus = [a.copy() for a in args]
                minus = [a.copy() for a in args]
                plus[which][k] += h
                minus[which][k] -= h
                fd[:, k] = (_np(robot.rnea(*plus)) - _np(robot.rnea(*minus))).ravel() / (2 * h)
            err = np.abs(jacs[which] - fd)
            assert np.all(err <= 1e-5 * (1 + np.abs(fd))), (which, err.max())


# ---------------------------------------------------------------------------------------- kinematics
def test_frame_placements_match_pinocchio(robot, pin_data):
    m = robot.model
    for q, v, _ in STATES:
        q_pin, _ = planner_to_pinocchio(q, v)
        pin.framesForwardKinematics(m, pin_data, q_pin)
        for name in FRAMES:
            oMf = pin_data.oMf[m.getFrameId(name)]
            p, R = robot.fk_frame(name)(q)
            np.testing.assert_allclose(_np(p).ravel(), oMf.translation, rtol=0, atol=1e-9)
            np.testing.assert_allclose(_np(R), oMf.rotation, rtol=0, atol=1e-9)
        P = _np(robot.contact_positions(q))
        for k, name in enumerate(CONTACTS):
            np.testing.assert_allclose(P[:, k], pin_data.oMf[m.getFrameId(name)].translation, atol=1e-9)


def test_contact_jacobian_matches_pinocchio_local_world_aligned(robot, pin_data):
    """J = J_LWA[:3] diag(R^T, R^T, I): Pinocchio's Jacobian maps v_pin, ours the planner v."""
    m = robot.model
    for q, v, _ in STATES:
        q_pin, v_pin = planner_to_pinocchio(q, v)
        pin.computeJointJacobians(m, pin_data, q_pin)
        pin.updateFramePlacements(m, pin_data)
        R = pin_data.oMi[1].rotation
        T = np.eye(NV)
        T[0:3, 0:3] = R.T
        T[3:6, 3:6] = R.T
        for name in FRAMES:
            J_ref = pin.getFrameJacobian(m, pin_data, m.getFrameId(name), pin.LOCAL_WORLD_ALIGNED)[:3]
            J = _np(robot.contact_jacobian(name)(q))
            np.testing.assert_allclose(J, J_ref @ T, rtol=0, atol=1e-9)
            np.testing.assert_allclose(J @ v, J_ref @ v_pin, rtol=0, atol=1e-9)


def test_contact_jacobian_matches_finite_differences_along_B_v(robot):
    """Column k of J = d/dt p_c(q) along q_dot = B(Theta) e_k; also J v for the random v."""
    h = 1e-5
    for q, v, _ in STATES:
        B = _np(robot.B(q[3:6]))
        directions = np.column_stack([np.eye(NV), v])
        for name in CONTACTS + HANDS:
            fk = robot.fk_frame(name)
            J = _np(robot.contact_jacobian(name)(q))
            for k in range(directions.shape[1]):
                dq = B @ directions[:, k]
                fd = (_np(fk(q + h * dq)[0]) - _np(fk(q - h * dq)[0])).ravel() / (2 * h)
                np.testing.assert_allclose(J @ directions[:, k], fd, rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------------ timing
def test_rnea_and_jacobian_evaluate_within_20ms_per_call(robot):
    """Information (printed with -s): one-stage evaluation times of the SX functions."""
    q, v, vdot = STATES[0]
    F = np.full(3 * len(CONTACTS), 50.0)
    lines = []
    for fun, args in ((robot.rnea, (q, v, vdot)), (robot.rnea_jacobian, (q, v, vdot)),
                      (robot.rnea_with_contacts, (q, v, vdot, F))):
        fun(*args)
        n = 300
        t0 = time.perf_counter()
        for _ in range(n):
            fun(*args)
        t_call = (time.perf_counter() - t0) / n
        # the same function through a preallocated buffer (no Python argument conversion)
        buf, f_eval = fun.buffer()
        ins = [np.ascontiguousarray(a, dtype=float) for a in args]
        outs = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        for i, a in enumerate(ins):
            buf.set_arg(i, memoryview(a))
        for i, o in enumerate(outs):
            buf.set_res(i, memoryview(o))
        f_eval()
        t0 = time.perf_counter()
        for _ in range(n):
            f_eval()
        t_buf = (time.perf_counter() - t0) / n
        lines.append(f"{fun.name():20s} {fun.n_instructions():6d} SX instructions: "
                     f"{t_call * 1e6:8.1f} us/call (numpy args), {t_buf * 1e6:8.1f} us/call (buffer)")
        assert t_call < 0.02 and t_buf < 0.02
    print("\n" + "\n".join(lines))


def test_posture_table_is_built_once_per_stance_and_read_only():
    """PostureTable.of: one table per stance and process, the same as a fresh one; its arrays
    cannot be written (it is shared by every NMPC of the process); another stance, another table,
    whose reference at the nominal height is that stance's own joints."""
    import dataclasses
    from services.planner.nmpc.posture import PostureTable
    from shared.config import load_stack_config
    from shared.robot.stance import nominal_qpos
    stance = load_stack_config().planner.stance
    t = PostureTable.of(stance)
    assert PostureTable.of(dataclasses.replace(stance)) is t
    fresh = PostureTable(stance)
    np.testing.assert_array_equal(t.heights, fresh.heights)
    np.testing.assert_array_equal(t.joints, fresh.joints)
    for a in (t.heights, t.joints):
        with pytest.raises(ValueError):
            a[0] = 0.0
    other = dataclasses.replace(stance, elbow=stance.elbow - 0.2)
    t2 = PostureTable.of(other)
    assert t2 is not t
    q = nominal_qpos(other)
    np.testing.assert_allclose(t2.joints_at(q[2]), q[7:], atol=2e-3)
