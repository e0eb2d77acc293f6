"""Rigid-body kinematics and inverse dynamics of the robot written in CasADi SX (pure: numpy, casadi,
pinocchio; the project's model file is only read when no model is given).

The pip ``pin`` wheel has no ``pinocchio.casadi``, so the algorithms are re-written here from the data
of a Pinocchio ``Model`` (``jointPlacements``, joint axes, ``inertias``, ``armature``, ``frames``) and
checked against Pinocchio in ``tests/test_nmpc_model.py``.

Conventions (nj actuated joints, here nj = 18, nq = nv = 6 + nj = 24)
--------------------------------------------------------------------
- Planner configuration ``q = [p, Theta, q_j]`` (nq,): ``p`` (3,) [m] position of the free-flyer
  (base) frame in the world; ``Theta = (roll, pitch, yaw)`` (3,) [rad] with
  ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (base-to-world rotation); ``q_j`` (nj,) [rad].
- Planner velocity ``v = [v_lin, omega, q_dot_j]`` (nv,): base linear velocity ``dp/dt`` [m/s] and
  base angular velocity [rad/s], BOTH in the WORLD frame; joint rates [rad/s].
- ``q_dot = B(Theta) v`` with ``B = diag(I3, E(Theta)^-1, I_nj)`` where ``omega = E(Theta) dTheta/dt``:
  ``E = [[cy cp, -sy, 0], [sy cp, cy, 0], [-sp, 0, 1]]``, singular at pitch = +-pi/2.
- Planner acceleration ``vdot = dv/dt`` (nv,) (world-frame base linear and angular accelerations).
- Pinocchio: ``v_pin = T(Theta) v`` with ``T = diag(R^T, R^T, I_nj)`` (base twist in the base frame),
  ``a_pin = d(v_pin)/dt = T vdot + [-(R^T omega) x (R^T v_lin), 0, 0]`` (the angular part has no extra
  term because ``d(R^T)/dt omega = -omega_b x (R^T omega) = -omega_b x omega_b = 0``).
- Generalized forces (output of ``rnea`` and ``rnea_with_contacts``), (nv,): the forces dual to
  ``v_pin``, exactly what ``pinocchio.rnea(q_pin, v_pin, a_pin)`` returns: rows 0:3 the base force
  [N] and rows 3:6 the base moment about the base origin [N m], both in the BASE frame; rows 6: the
  joint torques [N m] (armature included: ``+ armature_i * qddot_i``).  The forces dual to the
  planner velocity are ``T^T tau`` (only the base rows differ).
- Contact forces ``F`` (3 * n_contacts,): world-frame forces [N] applied by the environment at the
  contact points, stacked in the order of ``contacts``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from shared.errors import ModelError
from shared.robot import conventions
from shared.robot.layout import CONTACTS

_REVOLUTE_TYPES = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")


# --------------------------------------------------------------------------------------------- numpy
def euler_rate_map_np(theta: np.ndarray) -> np.ndarray:
    """E(Theta)^-1 (3, 3): world angular velocity [rad/s] -> Euler ZYX rates (roll, pitch, yaw)."""
    _, p, y = theta
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [cy * sp / cp, sy * sp / cp, 1.0]])


def planner_to_pinocchio(q: np.ndarray, v: np.ndarray, vdot: np.ndarray | None = None):
    """Planner (q (nq,), v (nv,) [, vdot (nv,)]) -> Pinocchio (q_pin (nq+1,), v_pin (nv,) [, a_pin (nv,)]).

    ``q_pin = [p, quat (x, y, z, w), q_j]``; ``v_pin = [R^T v_lin, R^T omega, q_dot_j]``;
    ``a_pin = d(v_pin)/dt = [R^T a_lin - (R^T omega) x (R^T v_lin), R^T alpha, q_ddot_j]``.
    """
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    R = conventions.rpy_to_rot(q[3:6])
    qw, qx, qy, qz = conventions.rot_to_quat(R)
    q_pin = np.concatenate([q[:3], [qx, qy, qz, qw], q[6:]])
    v_lin, omega = R.T @ v[:3], R.T @ v[3:6]
    v_pin = np.concatenate([v_lin, omega, v[6:]])
    if vdot is None:
        return q_pin, v_pin
    vdot = np.asarray(vdot, dtype=float)
    a_pin = np.concatenate([R.T @ vdot[:3] - np.cross(omega, v_lin), R.T @ vdot[3:6], vdot[6:]])
    return q_pin, v_pin, a_pin


def pinocchio_to_planner(q_pin: np.ndarray, v_pin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio (q_pin (nq+1,), v_pin (nv,)) -> planner (q (nq,), v (nv,))."""
    q_pin = np.asarray(q_pin, dtype=float)
    v_pin = np.asarray(v_pin, dtype=float)
    qx, qy, qz, qw = q_pin[3:7]
    R = conventions.quat_to_rot(qw, qx, qy, qz)
    q = np.concatenate([q_pin[:3], conventions.rot_to_rpy(R), q_pin[7:]])
    v = np.concatenate([R @ v_pin[:3], R @ v_pin[3:6], v_pin[6:]])
    return q, v


def to_planner(q_mj: np.ndarray, v_mj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo (qpos (nq+1,), qvel (nv,)) -> planner (q (nq,), v (nv,)); see ``shared.robot.conventions``."""
    return conventions.mujoco_to_planner(np.asarray(q_mj, dtype=float), np.asarray(v_mj, dtype=float))


# ------------------------------------------------------------------------------------ symbolic helpers
def rpy_to_rot_sx(theta: ca.SX) -> ca.SX:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (3, 3) of Theta = (roll, pitch, yaw) (3,) [rad]."""
    cr, sr = ca.cos(theta[0]), ca.sin(theta[0])
    cp, sp = ca.cos(theta[1]), ca.sin(theta[1])
    cy, sy = ca.cos(theta[2]), ca.sin(theta[2])
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr))


def euler_rate_map_sx(theta: ca.SX) -> ca.SX:
    """E(Theta)^-1 (3, 3), symbolic version of ``euler_rate_map_np``."""
    cp, sp = ca.cos(theta[1]), ca.sin(theta[1])
    cy, sy = ca.cos(theta[2]), ca.sin(theta[2])
    m = ca.SX(3, 3)
    m[0, 0], m[0, 1] = cy / cp, sy / cp
    m[1, 0], m[1, 1] = -sy, cy
    m[2, 0], m[2, 1], m[2, 2] = cy * sp / cp, sy * sp / cp, 1
    return m


def _skew(r) -> ca.SX:
    """[r]x (3, 3) with [r]x b = r x b."""
    m = ca.SX(3, 3)
    m[0, 1], m[0, 2] = -r[2], r[1]
    m[1, 0], m[1, 2] = r[2], -r[0]
    m[2, 0], m[2, 1] = -r[1], r[0]
    return m


def _const_vec(x: np.ndarray) -> ca.DM:
    """(3,) numpy -> DM column with the exact zeros dropped from the sparsity (fewer SX operations)."""
    d = ca.DM(np.asarray(x, dtype=float).reshape(3, 1))
    return ca.sparsify(d)


def _const_mat(x: np.ndarray) -> ca.DM:
    return ca.sparsify(ca.DM(np.asarray(x, dtype=float)))


def _cross(a, b):
    """a x b for (3,) casadi columns (SX or sparse DM)."""
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit_axis(axis: np.ndarray) -> tuple[int, float] | None:
    """(k, sign) if axis = sign * e_k exactly, else None."""
    nz = np.flatnonzero(axis != 0.0)
    if len(nz) == 1 and abs(axis[nz[0]]) == 1.0:
        return int(nz[0]), float(axis[nz[0]])
    return None


def _axis_rotation_sx(axis: np.ndarray, c, s) -> ca.SX:
    """Rotation (3, 3) about the unit ``axis`` (3,) by the angle whose cos, sin are ``c``, ``s``."""
    unit = _unit_axis(axis)
    m = ca.SX(3, 3)
    if unit is not None:
        k, sign = unit
        s = sign * s
        i, j = (k + 1) % 3, (k + 2) % 3
        m[k, k] = 1
        m[i, i], m[i, j] = c, -s
        m[j, i], m[j, j] = s, c
        return m
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return ca.DM.eye(3) + s * _const_mat(K) + (1 - c) * _const_mat(K @ K)


def _axis_rotation_np(axis: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _times_axis(R, axis: np.ndarray):
    """R @ axis for a numeric (3,) axis, using a column of R when axis = +-e_k."""
    unit = _unit_axis(axis)
    if unit is not None:
        return unit[1] * R[:, unit[0]]
    return ca.mtimes(R, ca.DM(axis))


def _dot_axis(axis: np.ndarray, f):
    unit = _unit_axis(axis)
    if unit is not None:
        return unit[1] * f[unit[0]]
    return ca.dot(ca.DM(axis), f)


# ------------------------------------------------------------------------------------------ model data
@dataclass(frozen=True)
class JointInfo:
    """One joint of the tree (Pinocchio joint id ``index`` >= 1).

    ``kind`` is "free_flyer" (index 1, the base) or "revolute"; ``axis`` (3,) the unit revolute axis
    in the joint frame; ``placement_rotation`` (3, 3) / ``placement_translation`` (3,) [m] the joint
    frame in the parent joint frame at q_j = 0 (``model.jointPlacements``); ``mass`` [kg], ``lever``
    (3,) [m] centre of mass in the joint frame, ``inertia`` (3, 3) [kg m^2] about the centre of mass;
    ``armature`` [kg m^2]; ``iv`` index in the planner velocity (and, for revolute joints, in the
    planner configuration).
    """
    index: int
    name: str
    parent: int
    kind: str
    axis: np.ndarray
    placement_rotation: np.ndarray
    placement_translation: np.ndarray
    mass: float
    lever: np.ndarray
    inertia: np.ndarray
    armature: float
    iv: int


@dataclass(frozen=True)
class FrameInfo:
    """A frame: ``parent`` joint id and its placement (rotation (3, 3), translation (3,) [m]) in it."""
    name: str
    parent: int
    rotation: np.ndarray
    translation: np.ndarray


def _default_model() -> pin.Model:
    from shared.robot import MODEL_PATH
    return pin.buildModelFromMJCF(str(MODEL_PATH))


class CasadiRobot:
    """CasADi SX kinematics and inverse dynamics of a floating-base tree of revolute joints.

    Built from a Pinocchio ``model`` (default: the project's ``humanoid.xml``) whose joint 1 is a free
    flyer attached to the world with an identity placement and whose other joints are 1-dof revolute.

    Attributes (``casadi.Function``, SX; all vectors are columns; see the module docstring):
      ``rnea(q, v, vdot) -> tau`` (nv,);
      ``rnea_with_contacts(q, v, vdot, F) -> tau - sum_c J_c^T F_c`` (nv,), same convention as ``rnea``;
      ``rnea_jacobian(q, v, vdot) -> (d tau/dq, d tau/dv, d tau/dvdot)`` each (nv, nv);
      ``euler_rate_map(Theta) -> E(Theta)^-1`` (3, 3); ``B(Theta) -> B`` (nv, nv) (q_dot = B v);
      ``velocity_to_pinocchio(Theta) -> T`` (nv, nv) (v_pin = T v);
      ``contact_positions(q) -> P`` (3, n_contacts) [m] world positions of ``contacts``.
    Methods ``fk_frame(name)`` and ``contact_jacobian(name)`` return (cached) Functions.
    """

    def __init__(self, model: pin.Model | None = None, contacts: tuple[str, ...] = CONTACTS):
        self.model = _default_model() if model is None else model
        m = self.model
        if m.njoints < 2 or m.joints[1].shortname() != "JointModelFreeFlyer" or m.parents[1] != 0:
            raise ModelError("joint 1 must be a free flyer attached to the world")
        if not m.jointPlacements[1].isIdentity():
            raise ModelError("the free flyer must have an identity joint placement")
        if m.nq != m.nv + 1:
            raise ModelError("only one quaternion (the free flyer) is supported")
        self.nv = m.nv
        self.nq = m.nv           #: planner configuration size (Euler angles instead of quaternion)
        self.nj = m.nv - 6
        self.gravity = np.array(m.gravity.linear, dtype=float)   #: (3,) [m/s^2]
        self.joints: tuple[JointInfo, ...] = tuple(self._joint_info(i) for i in range(1, m.njoints))
        self._joint = {j.index: j for j in self.joints}
        self.frames: dict[str, FrameInfo] = {}
        for f in m.frames:
            if f.name not in self.frames:      # JOINT and BODY frames share names and placements
                self.frames[f.name] = FrameInfo(f.name, int(f.parentJoint),
                                                np.array(f.placement.rotation),
                                                np.array(f.placement.translation))
        self.contacts = tuple(contacts)
        for c in self.contacts:
            self._frame(c)
        self.base_armature = np.array(m.armature[:6], dtype=float)
        self._fk_cache: dict[str, ca.Function] = {}
        self._jac_cache: dict[str, ca.Function] = {}
        self._build()

    # ------------------------------------------------------------------------------------ extraction
    def _joint_info(self, i: int) -> JointInfo:
        m = self.model
        jm = m.joints[i]
        kind = jm.shortname()
        inertia = m.inertias[i]
        placement = m.jointPlacements[i]
        common = dict(index=i, name=m.names[i], parent=int(m.parents[i]),
                      placement_rotation=np.array(placement.rotation),
                      placement_translation=np.array(placement.translation),
                      mass=float(inertia.mass), lever=np.array(inertia.lever),
                      inertia=np.array(inertia.inertia), iv=int(jm.idx_v))
        if i == 1:
            return JointInfo(kind="free_flyer", axis=np.zeros(3), armature=0.0, **common)
        if kind not in _REVOLUTE_TYPES:
            raise ModelError(f"joint {m.names[i]}: type {kind} is not supported")
        # axis from the motion subspace, then check the joint transform is the rotation about it
        jd = jm.createData()
        q = pin.neutral(m)
        angle = 0.7
        q[jm.idx_q] = angle
        jm.calc(jd, q)
        S = np.asarray(jd.S).reshape(6)
        axis = S[3:].copy()
        if np.any(S[:3] != 0.0) or abs(np.linalg.norm(axis) - 1.0) > 1e-12:
            raise ModelError(f"joint {m.names[i]}: not a unit revolute axis: {S}")
        if (np.abs(np.asarray(jd.M.translation)).max() > 1e-14
                or np.abs(np.asarray(jd.M.rotation) - _axis_rotation_np(axis, angle)).max() > 1e-12):
            raise ModelError(f"joint {m.names[i]}: transform is not a rotation about {axis}")
        return JointInfo(kind="revolute", axis=axis, armature=float(m.armature[jm.idx_v]), **common)

    def _frame(self, name: str) -> FrameInfo:
        try:
            return self.frames[name]
        except KeyError:
            raise ModelError(f"unknown frame {name!r}; frames of the model: {', '.join(self.frames)}") from None

    # ------------------------------------------------------------------------------ symbolic algebra
    def _local_placements(self, q):
        """Per joint id: (R (3, 3) SX, p (3,) DM) of the joint frame in its parent's frame at q."""
        out = {1: (rpy_to_rot_sx(q[3:6]), q[0:3])}
        for j in self.joints[1:]:
            qi = q[j.iv]
            Rj = _axis_rotation_sx(j.axis, ca.cos(qi), ca.sin(qi))
            R = ca.mtimes(_const_mat(j.placement_rotation), Rj)
            out[j.index] = (R, _const_vec(j.placement_translation))
        return out

    def _world_placements(self, q):
        """Per joint id: (R (3, 3), p (3,)) of the joint frame in the world at q (id 0: the world)."""
        local = self._local_placements(q)
        out = {0: (ca.SX.eye(3), ca.SX.zeros(3, 1))}
        for j in self.joints:
            Rp, pp = out[j.parent]
            R, p = local[j.index]
            if j.parent == 0:
                out[j.index] = (R, p)
            else:
                out[j.index] = (ca.mtimes(Rp, R), pp + ca.mtimes(Rp, p))
        return out

    def _frame_placement_expr(self, world, name: str):
        f = self._frame(name)
        R, p = world[f.parent]
        return p + ca.mtimes(R, _const_vec(f.translation)), ca.mtimes(R, _const_mat(f.rotation))

    def _chain(self, joint: int) -> list[JointInfo]:
        out = []
        while joint > 1:
            out.append(self._joint[joint])
            joint = self._joint[joint].parent
        return out

    def _point_jacobian_expr(self, q, world, name: str):
        """(3, nv) world linear Jacobian w.r.t. planner v of frame ``name``'s origin, and the point.

        Point velocity = v_lin + omega x (p_c - p) + sum_joints (R_j a_j) x (p_c - o_j) q_dot_j,
        all vectors in the world frame (the base twist is taken at the base origin p).
        """
        pc, _ = self._frame_placement_expr(world, name)
        f = self._frame(name)
        J = ca.SX(3, self.nv)
        if f.parent == 0:
            return J, pc
        J[:, 0:3] = ca.SX.eye(3)
        J[:, 3:6] = -_skew(pc - q[0:3])
        for j in self._chain(f.parent):
            Rj, oj = world[j.index]
            J[:, j.iv] = _cross(_times_axis(Rj, j.axis), pc - oj)
        return J, pc

    def _rnea_expr(self, q, v, a):
        """Recursive Newton-Euler in the joint frames (Pinocchio's algorithm), generalized forces (nv,).

        Spatial vectors are (linear, angular) pairs of (3,) columns in the joint frame at its origin.
        """
        local = self._local_placements(q)
        R0 = local[1][0]
        g_up = _const_vec(-self.gravity)
        vl_b = ca.mtimes(R0.T, v[0:3])
        w_b = ca.mtimes(R0.T, v[3:6])
        al_nog = ca.mtimes(R0.T, a[0:3]) - _cross(w_b, vl_b)    # a_pin linear part
        alpha_b = ca.mtimes(R0.T, a[3:6])
        vel = {1: (vl_b, w_b)}
        acc = {1: (al_nog + ca.mtimes(R0.T, g_up), alpha_b)}   # with -gravity, as Pinocchio
        # forward pass
        for j in self.joints[1:]:
            R, p = local[j.index]
            RT = R.T
            vlp, wp = vel[j.parent]
            alp, alphap = acc[j.parent]
            qd, qdd = v[j.iv], a[j.iv]
            w_in = ca.mtimes(RT, wp)
            vl = ca.mtimes(RT, vlp + _cross(wp, p))
            aq = _const_vec(j.axis) * qd
            vel[j.index] = (vl, w_in + aq)
            acc[j.index] = (ca.mtimes(RT, alp + _cross(alphap, p)) + _cross(vl, aq),
                            ca.mtimes(RT, alphap) + _const_vec(j.axis) * qdd + _cross(w_in, aq))
        # body forces f = I a + v x* (I v)
        force = {}
        for j in self.joints:
            vl, w = vel[j.index]
            al, alpha = acc[j.index]
            c, Ic, mass = _const_vec(j.lever), _const_mat(j.inertia), j.mass
            hl = mass * (vl - _cross(c, w))
            ha = ca.mtimes(Ic, w) + _cross(c, hl)
            fl = mass * (al - _cross(c, alpha))
            fa = ca.mtimes(Ic, alpha) + _cross(c, fl)
            force[j.index] = [fl + _cross(w, hl), fa + _cross(w, ha) + _cross(vl, hl)]
        # backward pass
        tau = [None] * self.nv
        for j in reversed(self.joints[1:]):
            fl, fa = force[j.index]
            tau[j.iv] = _dot_axis(j.axis, fa) + j.armature * a[j.iv]
            R, p = local[j.index]
            Rfl = ca.mtimes(R, fl)
            parent = force[j.parent]
            parent[0] = parent[0] + Rfl
            parent[1] = parent[1] + ca.mtimes(R, fa) + _cross(p, Rfl)
        fl, fa = force[1]
        base = ca.vertcat(fl, fa)
        if np.any(self.base_armature != 0.0):
            base = base + ca.DM(self.base_armature) * ca.vertcat(al_nog, alpha_b)
        return ca.vertcat(base, *tau[6:])

    def _contact_generalized_force_expr(self, q, F):
        """sum_c J_c^T F_c mapped to the ``rnea`` convention (T^-T, base rows in the base frame), (nv,)."""
        world = self._world_placements(q)
        gf = ca.SX.zeros(self.nv, 1)
        for k, name in enumerate(self.contacts):
            J, _ = self._point_jacobian_expr(q, world, name)
            gf = gf + ca.mtimes(J.T, F[3 * k:3 * k + 3])
        RT = rpy_to_rot_sx(q[3:6]).T
        return ca.vertcat(ca.mtimes(RT, gf[0:3]), ca.mtimes(RT, gf[3:6]), gf[6:])

    # ------------------------------------------------------------------------------- casadi functions
    def _build(self) -> None:
        nv, nc = self.nv, len(self.contacts)
        q = ca.SX.sym("q", nv)
        v = ca.SX.sym("v", nv)
        a = ca.SX.sym("vdot", nv)
        F = ca.SX.sym("F", 3 * nc)
        theta = ca.SX.sym("Theta", 3)
        tau = self._rnea_expr(q, v, a)
        self.rnea = ca.Function("rnea", [q, v, a], [tau], ["q", "v", "vdot"], ["tau"], {"cse": True})
        tau_c = tau - self._contact_generalized_force_expr(q, F)
        self.rnea_with_contacts = ca.Function(
            "rnea_with_contacts", [q, v, a, F], [tau_c], ["q", "v", "vdot", "F"], ["tau"], {"cse": True})
        # one Jacobian w.r.t. the stacked (q, v, vdot) shares more work than three (44k vs 59k ops)
        J = ca.jacobian(tau, ca.vertcat(q, v, a))
        self.rnea_jacobian = ca.Function(
            "rnea_jacobian", [q, v, a], [J[:, 0:nv], J[:, nv:2 * nv], J[:, 2 * nv:3 * nv]],
            ["q", "v", "vdot"], ["dtau_dq", "dtau_dv", "dtau_dvdot"], {"cse": True})
        Einv = euler_rate_map_sx(theta)
        self.euler_rate_map = ca.Function("euler_rate_map", [theta], [Einv], ["Theta"], ["E_inv"])
        B = ca.SX.eye(nv)
        B[3:6, 3:6] = Einv
        self.B = ca.Function("B", [theta], [B], ["Theta"], ["B"])
        T = ca.SX.eye(nv)
        RT = rpy_to_rot_sx(theta).T
        T[0:3, 0:3] = RT
        T[3:6, 3:6] = RT
        self.velocity_to_pinocchio = ca.Function("velocity_to_pinocchio", [theta], [T], ["Theta"], ["T"])
        world = self._world_placements(q)
        P = ca.horzcat(*[self._frame_placement_expr(world, c)[0] for c in self.contacts])
        self.contact_positions = ca.Function("contact_positions", [q], [P], ["q"], ["P"], {"cse": True})

    def fk_frame(self, name: str) -> ca.Function:
        """Function q (nq,) -> (position (3,) [m], rotation (3, 3)) of frame ``name`` in the world."""
        if name not in self._fk_cache:
            q = ca.SX.sym("q", self.nq)
            p, R = self._frame_placement_expr(self._world_placements(q), name)
            self._fk_cache[name] = ca.Function(f"fk_{_ident(name)}", [q], [p, R], ["q"], ["p", "R"],
                                               {"cse": True})
        return self._fk_cache[name]

    def frame_positions(self, names: tuple[str, ...]) -> ca.Function:
        """Function q (nq,) -> P (3, len(names)) [m]: world positions of the frames' origins."""
        key = "|".join(names)
        if key not in self._fk_cache:
            q = ca.SX.sym("q", self.nq)
            world = self._world_placements(q)
            P = ca.horzcat(*[self._frame_placement_expr(world, n)[0] for n in names])
            self._fk_cache[key] = ca.Function("frame_positions", [q], [P], ["q"], ["P"], {"cse": True})
        return self._fk_cache[key]

    def contact_jacobian(self, name: str) -> ca.Function:
        """Function q (nq,) -> J (3, nv): world velocity of frame ``name``'s origin = J v (planner v)."""
        if name not in self._jac_cache:
            q = ca.SX.sym("q", self.nq)
            J, _ = self._point_jacobian_expr(q, self._world_placements(q), name)
            self._jac_cache[name] = ca.Function(f"jac_{_ident(name)}", [q], [J], ["q"], ["J"],
                                                {"cse": True})
        return self._jac_cache[name]


@functools.cache
def default_robot() -> CasadiRobot:
    """The process's robot of the project's model and contacts, built once (~0.7 s of symbolic
    work): every NMPC of a process (a planner rebuilt in place, a campaign worker's next
    configuration, the tests) shares it. Its Functions are immutable; its frame caches only grow."""
    return CasadiRobot()


def _ident(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name)


if __name__ == "__main__":      # timing information: python -m services.planner.nmpc.model
    import time

    robot = CasadiRobot()
    rng = np.random.default_rng(0)
    args = [rng.standard_normal(robot.nv) * 0.3 for _ in range(3)]
    for fun in (robot.rnea, robot.rnea_jacobian, robot.rnea_with_contacts):
        extra = [rng.standard_normal(3 * len(robot.contacts))] if fun.n_in() == 4 else []
        fun(*args, *extra)
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            fun(*args, *extra)
        dt = (time.perf_counter() - t0) / n
        print(f"{fun.name():20s} {fun.n_instructions():6d} instructions  {dt * 1e6:8.1f} us/call")
