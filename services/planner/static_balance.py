"""Static balance: the planner's STATIC mode, the NMPC's initial guess and fallback (pure core).

A standing balance controller. From the measured state (converted with ``shared.robot.conventions``)
a PD law on the base pose relative to the feet gives a desired base acceleration; the whole-body
inverse dynamics at the *measured* configuration turn it into a desired base wrench; a small QP
distributes that wrench over the four contact points (heel and toe of each foot); the joint torques
that go with those forces are the plan's feed-forward torques. The joint targets stay the nominal
stance (``shared.robot.stance``). At rest in the nominal stance the PD asks for nothing and the plan
is the static (gravity) balance.

Why feedback: without ankle roll each foot's heel-toe line is a passive roll pivot, so in the
frontal plane the stance is a four-bar linkage held by the two hip ab/ad PD joints only, an unstable
equilibrium; gravity torques computed at the measured joints, plus the PD on the base, stabilise it.

Base PD (``PlannerConfig.balance``): feet frame origin c = mean of the contact points, yaw psi =
direction of the sum of the heel->toe vectors; reference = the nominal base pose in that frame
(``base_offset``, roll = pitch = 0). With e_p = c + Rz(psi) base_offset - p, e_R = log(R_ref R^T)
and the world-frame base velocities v, w:

    a_lin = kp_position e_p - kd_position v,    alpha = kp_orientation e_R - kd_orientation w

(``BalanceResult.a_des``), handed to Pinocchio as the derivative of the base-frame twist
(a[:3] = R^T a_lin - w_b x v_b, a[3:6] = R^T alpha). Inverse dynamics ``rnea(q, v, a)`` at the
measured q, v with zero joint accelerations.

Force QPs (fixed sparsity; OSQP, value updates of A's balance block and of l, u only; warm-started,
polished; adaptive rho on a fixed iteration interval, so nothing depends on the wall clock). Variables:
the world-frame contact forces F (``layout.CONTACTS`` order, 3 each) in units of the weight W = m g.

- exact QP (12 variables): cost 0.5 ||F - F_even||^2 (F_even: W/4 up at every contact); the 6
  free-flyer rows of the inverse dynamics as equalities, ``rnea(q, v, a)[:6] = sum_c J_c^T F_c``
  (J_c LOCAL_WORLD_ALIGNED); the inscribed friction pyramid ``|F_x|, |F_y| <= mu / sqrt(2) F_z``;
  ``F_z >= min_normal_force``.
- soft QP (18 variables, the same rows), used when the exact one is not solved (a wrench beyond
  what the bounds allow, e.g. a strong push): slacks s on the balance rows weighted by
  :data:`WRENCH_WEIGHT`; always feasible, it gives the forces closest to the desired wrench. Two
  QPs rather than one soft QP with a huge weight, which is too ill-conditioned for ADMM.
- neither solved: the plan carries F_even and ``BalanceResult.solved`` is False (nothing raised).

Plan (``shared.messages.Plan``): knots ``k * dt_s``, k = 0..N; every knot q = measured base pose and
nominal joints, v = 0; ``tau`` (:data:`TAU_ROWS` identical rows) = the joint rows of
``rnea(q, v, a) - sum_c J_c^T F_c``. ``timing_ms``: qp_data, qp_step, line_search (0), total.
``residuals``: OSQP's primal and dual (times W); base_wrench = the part of the desired wrench the
forces do not deliver; balance = the distance from the gravity balance. ``margins`` (negative =
violated): friction, torque, joint_position, normal_force. Which QP was used: ``StaticBalance.last``.

``solve(q)`` without velocity or acceleration is the gravity balance at q (the NMPC's initial guess
uses it with ``pinocchio_q``: the nominal joints).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
import osqp
import pinocchio as pin
import scipy.sparse as sp

from shared.config import PlannerConfig
from shared.errors import WbmpcError
from shared.messages import Plan, State
from shared.robot.conventions import mujoco_to_pinocchio, mujoco_to_planner
from shared.robot.layout import (CONTACTS, NC, NJ, NQ, NV, POSITION_LOWER, POSITION_UPPER,
                                 TORQUE_LIMIT)
from shared.robot.model import pinocchio_model
from shared.robot.stance import nominal_qpos

__all__ = ["StaticBalance", "BalanceResult", "TAU_ROWS", "N_ROWS", "N_VARS", "N_SOFT_VARS",
           "OSQP_SETTINGS", "SOFT_OSQP_SETTINGS", "WRENCH_WEIGHT"]

TAU_ROWS = 2          #: rows of Plan.tau (knots 0 and 1, identical)
_MAX_KNOTS = 256      #: shared.messages bound on the number of knots

_NF = 3 * NC                    #: 12 force components
N_VARS = _NF                    #: 12 variables of the exact QP
_NS = 6                         #: 6 slack variables of the base-wrench rows (soft QP)
N_SOFT_VARS = _NF + _NS         #: 18 variables of the soft QP
_R_EQ = 0                       #: first base-wrench row (6 rows)
_R_FRIC = 6                     #: first friction row (4 per contact)
_R_FZ = _R_FRIC + 4 * NC        #: first normal-force row (1 per contact)
N_ROWS = _R_FZ + NC             #: 26 rows of A

#: soft QP: weight of the base-wrench slack (force rows in W, moment rows in W m) relative to
#: the weight 1 of the even-loading term (in W); see the module docstring
WRENCH_WEIGHT = 1.0e4

#: OSQP settings of the exact QP (fixed adaptive-rho interval: no dependence on timing)
OSQP_SETTINGS = dict(verbose=False, eps_abs=1e-9, eps_rel=1e-9, eps_prim_inf=1e-6,
                     eps_dual_inf=1e-6, max_iter=500, polishing=True, polish_refine_iter=3,
                     warm_starting=True, adaptive_rho=True, adaptive_rho_interval=25,
                     check_termination=5, scaling=10)
#: the soft QP (always feasible) gets a larger iteration budget
SOFT_OSQP_SETTINGS = dict(OSQP_SETTINGS, max_iter=4000)

_BASE = 1            #: Pinocchio joint index of the free flyer (the base body frame)
_SOLVED = ("solved",)
_USABLE = ("solved", "solved inaccurate")


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class BalanceResult:
    """Outcome of one static-balance solve."""

    status: str              #: exact QP's OSQP status ("solved", "primal infeasible", ...)
    status_val: int          #: exact QP's OSQP status code (osqp.SolverStatus)
    soft_status: str         #: soft QP's OSQP status, "" when it was not needed
    exact: bool              #: the exact QP was solved: the forces deliver the desired wrench
    solved: bool             #: the forces are the solution of a solved QP (exact, else soft)
    forces: np.ndarray       #: (4, 3) contact forces, world frame [N]: the exact QP's solution,
                             #: else the soft QP's (if "solved" or "solved inaccurate"), else F_even
    tau: np.ndarray          #: (18,) joint torques rnea(q, v, a)_j - (J^T F)_j [N m]
    a_des: np.ndarray        #: (6,) desired base acceleration, world frame: linear acceleration
                             #: of the base origin [m/s^2], angular acceleration [rad/s^2]
                             #: (zero without feedback)
    wrench: np.ndarray       #: (6,) desired base wrench rnea(q, v, a)[:6] (base frame) [N, N m]
    base_residual: float     #: max |rnea(q,v,a)[:6] - (J^T F)[:6]| [N, N m]: desired wrench
                             #: not delivered
    static_residual: float   #: max |rnea(q,0,0)[:6] - (J^T F)[:6]| [N, N m]: distance from
                             #: the gravity balance (= base_residual when v = 0 and a = 0)
    iterations: int          #: OSQP iterations (exact + soft)
    primal_residual: float   #: OSQP primal residual of the QP used, unscaled to newtons (x W)
    dual_residual: float     #: OSQP dual residual of the QP used, unscaled to newtons (x W)
    qp_data_ms: float        #: kinematics, dynamics and QP update [ms]
    qp_step_ms: float        #: OSQP solves [ms]


class StaticBalance:
    """Static-balance controller: base PD -> desired wrench -> contact-force QP -> torques."""

    def __init__(self, cfg: PlannerConfig, wrench_weights: tuple[float, float] | None = None):
        """``wrench_weights`` = (force rows, moment rows) of the soft QP's slack cost (default: both
        ``WRENCH_WEIGHT``); the interpolator's stance hold gives the moments priority."""
        if not (cfg.dt_s > 0 and cfg.horizon_s > 0):
            raise WbmpcError(f"planner: dt_s ({cfg.dt_s}) and horizon_s ({cfg.horizon_s}) "
                             f"must be positive")
        n = int(round(cfg.horizon_s / cfg.dt_s))
        if not 1 <= n <= _MAX_KNOTS - 1:
            raise WbmpcError(f"planner: horizon_s / dt_s = {cfg.horizon_s / cfg.dt_s:.3f} gives "
                             f"{n} intervals; need 1..{_MAX_KNOTS - 1}")
        if not cfg.mu > 0:
            raise WbmpcError(f"planner: mu must be positive, got {cfg.mu}")
        bal = cfg.balance
        gains = (bal.kp_position, bal.kd_position, bal.kp_orientation, bal.kd_orientation)
        if not all(math.isfinite(g) and g >= 0 for g in gains):
            raise WbmpcError(f"planner: balance gains must be finite and non-negative, got {bal}")
        self.cfg = cfg
        self.n_intervals = n

        # --- model (shared, read-only) and own data
        self.model = pinocchio_model()
        self.data = self.model.createData()
        self._frame_ids = [self.model.getFrameId(c) for c in CONTACTS]
        for c, fid in zip(CONTACTS, self._frame_ids):
            if fid >= len(self.model.frames):
                raise WbmpcError(f"planner: contact frame {c!r} not in the Pinocchio model")
        self.mass = float(pin.computeTotalMass(self.model))
        self.weight = self.mass * float(np.linalg.norm(self.model.gravity.linear))
        if not 4 * cfg.min_normal_force < self.weight:
            raise WbmpcError(f"planner: 4 x min_normal_force = {4 * cfg.min_normal_force} N is "
                             f"not below the robot's weight {self.weight:.1f} N")
        self._fric = cfg.mu / math.sqrt(2.0)   #: pyramid slope a = mu / sqrt(2)

        # --- nominal joints and everything constant in a plan
        qpos_nom = nominal_qpos(cfg.stance)
        self.q_joints = np.array(qpos_nom[7:], dtype=float)
        self.q_joints.setflags(write=False)
        self._joint_margin = float(min(np.min(self.q_joints - POSITION_LOWER),
                                       np.min(POSITION_UPPER - self.q_joints)))
        self._qpin = np.zeros(NQ)
        self._qpin[7:] = self.q_joints
        self._v0 = np.zeros(NV)
        self._a0 = np.zeros(NV)
        k = n + 1
        self._knots = np.arange(k, dtype=float) * cfg.dt_s
        self._v = np.zeros((k, NV))
        self._contact = np.ones((n, NC))
        for a in (self._knots, self._v, self._contact):
            a.setflags(write=False)
        self.f_even = np.zeros((NC, 3))
        self.f_even[:, 2] = self.weight / NC
        self.f_even.setflags(write=False)

        # --- base PD reference: the nominal base pose relative to the feet frame
        self._kp = np.array([bal.kp_position] * 3 + [bal.kp_orientation] * 3)
        self._kd = np.array([bal.kd_position] * 3 + [bal.kd_orientation] * 3)
        q_up = self.pinocchio_q(qpos_nom)
        pin.framesForwardKinematics(self.model, self.data, q_up)
        c_nom = np.array([self.data.oMf[f].translation for f in self._frame_ids])
        yaw_nom = self._feet_yaw(c_nom)
        R_feet = _rz(yaw_nom)
        #: nominal base position relative to the mean contact point, in the feet (yaw) frame [m]
        self.base_offset = R_feet.T @ (q_up[:3] - c_nom.mean(axis=0))
        #: nominal base orientation relative to the feet (yaw) frame
        self.base_rotation = R_feet.T @ self.data.oMi[_BASE].rotation
        for a in (self.base_offset, self.base_rotation):
            a.setflags(write=False)

        # --- QP structure (values of the balance block filled per call). Exact QP: A (26 x 12);
        # soft QP: the same A with the slack block [-I; 0] appended as 6 more columns
        self._Jc = np.zeros((_NF, NV))             # stacked linear LWA Jacobians
        self._Adense = np.zeros((N_ROWS, _NF))
        mask = np.zeros((N_ROWS, _NF), dtype=bool)
        mask[_R_EQ:_R_EQ + 6, :] = True            # balance block: dense, all 72 entries kept
        a = self._fric
        for c in range(NC):
            ix, iy, iz = 3 * c, 3 * c + 1, 3 * c + 2
            r = _R_FRIC + 4 * c
            for j, (col, sgn) in enumerate(((ix, 1.0), (ix, -1.0), (iy, 1.0), (iy, -1.0))):
                self._Adense[r + j, col] = sgn
                self._Adense[r + j, iz] = -a
                mask[r + j, [col, iz]] = True
            self._Adense[_R_FZ + c, iz] = 1.0
            mask[_R_FZ + c, iz] = True
        # CSC by hand so that explicit zeros of the balance block stay in the pattern
        cols, rows = np.nonzero(mask.T)           # column-major, rows sorted within a column
        self._a_gather = rows * _NF + cols         # flat index into _Adense, in CSC data order
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=_NF))])
        self._A_rows, self._A_indptr = rows.astype(np.int64), indptr.astype(np.int64)
        nnz = len(rows)
        self._S_rows = np.concatenate([self._A_rows, np.arange(_R_EQ, _R_EQ + _NS)])
        self._S_indptr = np.concatenate([self._A_indptr, nnz + 1 + np.arange(_NS)])
        self._S_slack = -np.ones(_NS)

        self._l = np.full(N_ROWS, -np.inf)
        self._u = np.zeros(N_ROWS)
        self._l[_R_FZ:] = cfg.min_normal_force / self.weight
        self._u[_R_FZ:] = np.inf
        self._P = sp.identity(_NF, format="csc")
        self._qvec = -self.f_even.reshape(-1) / self.weight
        self._x_cold = self.f_even.reshape(-1) / self.weight
        wf, wm = (WRENCH_WEIGHT, WRENCH_WEIGHT) if wrench_weights is None else wrench_weights
        self._P_soft = sp.diags(np.r_[np.ones(_NF), np.full(3, wf), np.full(3, wm)], format="csc")
        self._q_soft = np.r_[self._qvec, np.zeros(_NS)]

        # --- OSQP set up once, at the nominal stance (upright base at the origin); the
        # nominal stance must be statically feasible with these bounds
        self._q_up = q_up
        self.setup_ms = 0.0
        self.reset()
        if not self.nominal.exact:
            raise WbmpcError(f"planner: static balance at the nominal stance not solved "
                             f"({self.nominal.status}); mu = {cfg.mu}, min_normal_force = "
                             f"{cfg.min_normal_force} N")
        self.last: BalanceResult | None = None   #: result of the latest plan()/solve() call

    # ------------------------------------------------------------------ configuration
    def pinocchio_q(self, qpos: np.ndarray) -> np.ndarray:
        """Pinocchio q (25,): base pose of MuJoCo ``qpos`` (quaternion normalised), nominal joints."""
        qpos = np.asarray(qpos, dtype=float)
        quat = qpos[3:7] / np.linalg.norm(qpos[3:7])
        q = self._qpin.copy()
        q[:3] = qpos[:3]
        q[3:7] = (quat[1], quat[2], quat[3], quat[0])   # (w, x, y, z) -> (x, y, z, w)
        return q

    def measured(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio (q (25,), v (24,)) of the measured state: base pose and joint angles,
        base twist in the base frame and joint rates (quaternion normalised)."""
        qpos = np.array(state.q, dtype=float)
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        return mujoco_to_pinocchio(qpos, np.asarray(state.v, dtype=float))

    @staticmethod
    def _feet_yaw(c: np.ndarray) -> float:
        """Yaw of the feet: direction of the sum of the two heel->toe vectors (xy) [rad]."""
        d = (c[0] - c[1]) + (c[2] - c[3])
        return math.atan2(d[1], d[0])

    # ------------------------------------------------------------------ base PD
    def _base_error(self, q: np.ndarray) -> np.ndarray:
        """Base pose error (6,), world frame, from the frame placements of ``q`` (computed)."""
        data = self.data
        c = np.array([data.oMf[f].translation for f in self._frame_ids])
        R_feet = _rz(self._feet_yaw(c))
        e = np.empty(6)
        e[:3] = c.mean(axis=0) + R_feet @ self.base_offset - q[:3]
        e[3:] = pin.log3(R_feet @ self.base_rotation @ data.oMi[_BASE].rotation.T)
        return e

    def _base_pd(self, q: np.ndarray, v: np.ndarray, hold_position: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Desired base acceleration (frame placements of ``q`` computed).

        Returns (a_world (6,), a_pin (6,)): the classical linear acceleration of the base origin
        and the angular acceleration, world frame; and the same as Pinocchio's base acceleration
        (base frame, d/dt of v[:6]) at velocity ``v``.
        """
        R = self.data.oMi[_BASE].rotation
        vl, wl = v[:3], v[3:6]
        vel = np.concatenate([R @ vl, R @ wl])
        e = self._base_error(q)
        if not hold_position:              # damping only: no pull towards the feet's middle
            e[:3] = 0.0
        a_w = self._kp * e - self._kd * vel
        a_pin = np.concatenate([R.T @ a_w[:3] - np.cross(wl, vl), R.T @ a_w[3:]])
        return a_w, a_pin

    def base_error(self, qpos: np.ndarray) -> np.ndarray:
        """Base pose error (6,) of MuJoCo ``qpos`` relative to the feet (its own joints), world
        frame: p_ref - p [m] and the rotation vector of R_ref R^T [rad]."""
        qpos = np.array(qpos, dtype=float)
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        q, _ = mujoco_to_pinocchio(qpos, self._v0)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self._base_error(q)

    # ------------------------------------------------------------------ QP
    def _kinematics(self, q: np.ndarray) -> None:
        """Fill the contact Jacobians and frame placements for ``q``."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        for c, fid in enumerate(self._frame_ids):
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            self._Jc[3 * c:3 * c + 3] = J[:3]

    def _qp_values(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC data of A (in the fixed pattern) and bounds l, u for base wrench ``g[:6]``."""
        self._Adense[_R_EQ:_R_EQ + 6] = self._Jc[:, :6].T
        ax = self._Adense.ravel()[self._a_gather]
        l, u = self._l.copy(), self._u.copy()
        l[_R_EQ:_R_EQ + 6] = u[_R_EQ:_R_EQ + 6] = g[:6] / self.weight
        return ax, l, u

    def _wrench(self, q: np.ndarray, v: np.ndarray | None, a_base: np.ndarray | None
                ) -> np.ndarray:
        """Kinematics of ``q``, then rnea(q, v, [a_base, 0]) (24,) (None: zero)."""
        v = self._v0 if v is None else np.asarray(v, dtype=float)
        a = self._a0.copy()
        if a_base is not None:
            a[:6] = a_base
        self._kinematics(q)
        return pin.rnea(self.model, self.data, q, v, a).copy()

    def qp_matrices(self, q: np.ndarray, v: np.ndarray | None = None,
                    a_base: np.ndarray | None = None
                    ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """The exact QP (P, q, A, l, u) in OSQP form at Pinocchio configuration ``q`` (25,),
        velocity ``v`` (24,) and base acceleration ``a_base`` (6,, Pinocchio's) (default 0).

        Variables x = F / W (F (12,) world-frame forces stacked by contact, W = m g); P is upper
        triangular CSC, A is CSC with the fixed pattern (explicit zeros kept).
        """
        ax, l, u = self._qp_values(self._wrench(q, v, a_base))
        A = sp.csc_matrix((ax, self._A_rows.copy(), self._A_indptr.copy()), shape=(N_ROWS, _NF))
        return self._P.copy(), self._qvec.copy(), A, l, u

    def soft_qp_matrices(self, q: np.ndarray, v: np.ndarray | None = None,
                         a_base: np.ndarray | None = None
                         ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray,
                                    np.ndarray]:
        """The soft QP (P, q, A, l, u): variables (F / W (12,), s (6,)), base rows
        J_b^T F / W - s = rnea_b / W, cost 0.5 ||F - F_even||^2 / W^2 + 0.5 s^T diag(w) s."""
        ax, l, u = self._qp_values(self._wrench(q, v, a_base))
        A = sp.csc_matrix((np.r_[ax, self._S_slack], self._S_rows.copy(),
                           self._S_indptr.copy()), shape=(N_ROWS, N_SOFT_VARS))
        return self._P_soft.copy(), self._q_soft.copy(), A, l, u

    def reset(self) -> None:
        """OSQP set up afresh at the nominal stance, its warm start gone (as built)."""
        self._solver = osqp.OSQP()
        self._soft = osqp.OSQP()
        self._cold_next = False
        self._setup(self._q_up)
        self.nominal: BalanceResult = self.solve(self._q_up)
        self.last = None

    def _setup(self, q: np.ndarray) -> None:
        t0 = time.perf_counter()
        self._solver.setup(*self.qp_matrices(q), **OSQP_SETTINGS)
        self._soft.setup(*self.soft_qp_matrices(q), **SOFT_OSQP_SETTINGS)
        self.setup_ms = 1e3 * (time.perf_counter() - t0)

    def solve(self, q: np.ndarray, v: np.ndarray | None = None,
              a_base: np.ndarray | None = None, *, feedback: bool = False,
              support: np.ndarray | None = None, hold_position: bool = True) -> BalanceResult:
        """Solve the force QP at Pinocchio configuration ``q`` (25,); never raises.

        v: Pinocchio velocity (24,) of the inverse dynamics (default 0).
        a_base: Pinocchio base acceleration (6,) (default 0: static balance).
        feedback: take the base acceleration from the base PD (``a_base`` must then be None);
        ``hold_position=False``: without its position term (damping of the base's velocity only).
        support: (4,) bool, the contacts that may carry force (``layout.CONTACTS`` order; default
        all): the others get zero force (a foot in the air).
        The exact QP is solved first; if it is not solved (desired wrench infeasible), the soft
        QP. Only the values of A, l and u are passed to OSQP (same sparsity as at setup).
        """
        t0 = time.perf_counter()
        model, data = self.model, self.data
        v = self._v0 if v is None else np.asarray(v, dtype=float)
        self._kinematics(q)
        a = self._a0.copy()
        a_w = np.zeros(6)
        if feedback:
            if a_base is not None:
                raise WbmpcError("static balance: give a_base or feedback=True, not both")
            a_w, a[:6] = self._base_pd(q, v, hold_position)
        elif a_base is not None:
            a[:6] = a_base
        g = pin.rnea(model, data, q, v, a).copy()
        gs = g[:6] if not (a[:6].any() or v.any()) else \
            pin.computeGeneralizedGravity(model, data, q)[:6].copy()
        ax, l, u = self._qp_values(g)
        if support is not None:
            air = ~np.asarray(support, dtype=bool)
            l[_R_FZ:][air] = 0.0
            u[_R_FZ:][air] = 0.0
        self._solver.update(Ax=ax, l=l, u=u)
        if self._cold_next:
            self._solver.warm_start(x=self._x_cold, y=np.zeros(N_ROWS))
        t1 = time.perf_counter()
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        exact = status in _SOLVED and res.x is not None and bool(np.all(np.isfinite(res.x)))
        self._cold_next = not exact
        soft_status = ""
        info = res.info
        iterations = int(info.iter)
        if exact:
            x = np.asarray(res.x, dtype=float)
        else:
            self._soft.update(Ax=np.r_[ax, self._S_slack], l=l, u=u)
            sres = self._soft.solve(raise_error=False)
            info = sres.info
            iterations += int(info.iter)
            soft_status = str(info.status)
            x = None if sres.x is None else np.asarray(sres.x, dtype=float)[:_NF]
            if not (soft_status in _USABLE and x is not None and bool(np.all(np.isfinite(x)))):
                x = None
        t2 = time.perf_counter()

        F = (x * self.weight).reshape(NC, 3) if x is not None else self.f_even.copy()
        if support is not None:          # OSQP meets l = u = 0 only to its tolerance (and the even
            F[air] = 0.0                 # split has force everywhere): a foot in the air carries none
        f = F.reshape(-1)
        JbF = self._Jc[:, :6].T @ f
        tau = g[6:] - self._Jc[:, 6:].T @ f

        def _newton(val: float) -> float:   # residual of x = F / W in newtons; finite for Plan
            val = float(val) * self.weight
            return val if math.isfinite(val) else sys.float_info.max

        result = BalanceResult(
            status=status, status_val=int(res.info.status_val), soft_status=soft_status,
            exact=exact, solved=exact or soft_status in _SOLVED, forces=F, tau=tau, a_des=a_w,
            wrench=g[:6].copy(), base_residual=float(np.max(np.abs(g[:6] - JbF))),
            static_residual=float(np.max(np.abs(gs - JbF))), iterations=iterations,
            primal_residual=_newton(info.prim_res), dual_residual=_newton(info.dual_res),
            qp_data_ms=1e3 * (t1 - t0), qp_step_ms=1e3 * (t2 - t1))
        self.last = result
        return result

    # ------------------------------------------------------------------ margins
    def margins(self, forces: np.ndarray, tau: np.ndarray) -> dict[str, float]:
        """Minimum constraint margins (negative = violated) of forces (4, 3) and tau (18,)."""
        fz = forces[:, 2]
        fric = self._fric * fz[:, None] - np.abs(forces[:, :2])     # pyramid |F_x|, |F_y|
        return {"friction": float(np.min(fric)),
                "torque": float(np.min(TORQUE_LIMIT - np.abs(tau))),
                "joint_position": self._joint_margin,
                "normal_force": float(np.min(fz - self.cfg.min_normal_force))}

    # ------------------------------------------------------------------ plan
    def plan(self, state: State) -> Plan:
        """Balance plan from ``state`` (seq = 0; the node sets it).

        Never raises on an unsolved QP: check ``self.last.solved`` / ``self.last.status``.
        """
        t0 = time.perf_counter()
        q_pin, v_pin = self.measured(state)
        r = self.solve(q_pin, v_pin, feedback=True)
        qp_planner, _ = mujoco_to_planner(np.asarray(state.q, dtype=float),
                                          np.asarray(state.v, dtype=float))

        k = self.n_intervals + 1
        q = np.empty((k, NV))
        q[:, :6] = qp_planner[:6]
        q[:, 6:] = self.q_joints
        forces = np.empty((self.n_intervals, NC, 3))
        forces[:] = r.forces
        tau = np.empty((TAU_ROWS, NJ))
        tau[:] = r.tau
        margins = self.margins(r.forces, r.tau)
        residuals = {"primal": r.primal_residual, "dual": r.dual_residual,
                     "balance": r.static_residual, "base_wrench": r.base_residual}
        timing = {"qp_data": r.qp_data_ms, "qp_step": r.qp_step_ms, "line_search": 0.0,
                  "total": 1e3 * (time.perf_counter() - t0)}
        return Plan(seq=0, t_ns=int(state.t_ns), mode="static", backend="osqp",
                    knots_s=self._knots, q=q, v=self._v, tau=tau, forces=forces,
                    contact=self._contact, timing_ms=timing, residuals=residuals,
                    margins=margins)
