"""Static balance: the planner's STATIC mode, the NMPC's initial guess and fallback (pure core).

Given a measured state, the robot is held at the nominal standing joints (``shared.robot.stance``)
with the *measured* base pose; a small QP distributes the weight over the four contact points so
that the whole body is in static equilibrium, and the joint torques that hold that equilibrium
are returned as feed-forward torques.

QP (12 variables, 26 rows, sparsity fixed at construction)
----------------------------------------------------------
Variables: the contact forces F = (F_c), c in ``layout.CONTACTS`` (left_toe, left_heel, right_toe,
right_heel), 3 components each, **world frame** [N], stacked as F[3c:3c+3]. The solver works on
x = F / W with W = m g (total weight, ~238 N) so that every number in the QP is O(1).

Cost: ``0.5 ||F - F_even||^2`` with F_even = (0, 0, W/4) for every contact (weight shared
equally). On the feasible set the vertical forces sum to W (the balance rows imply it), so this
cost equals ``0.5 ||F||^2`` minus a constant: both choices have the same minimiser; the F_even
form is kept because its optimum value is a readable "distance from even loading".
OSQP form: P = I (12x12, diagonal), q = -F_even / W.

Rows of A (l <= A x <= u):

- 0..5, balance (equality, l = u): the 6 free-flyer rows of Pinocchio's inverse dynamics,
  ``rnea(q, 0, 0)[:6] = sum_c J_c(q)[:3, :6]^T F_c``, with J_c the LOCAL_WORLD_ALIGNED Jacobian
  of contact frame c (the site frames of the model). Its linear rows map Pinocchio's v (base
  twist in the *base* frame) to the *world-frame* velocity of the contact point, so by virtual
  work ``J_c[:3]^T F_c`` is exactly the generalized force of a world-frame force applied at the
  point: the base rows come out as the base-frame wrench about the base origin, the same
  coordinates as ``rnea(...)[:6]``. No further mapping is needed; the tests check the balance
  against Pinocchio's rnea with the forces given as external joint wrenches and against MuJoCo.
  These 6x12 entries and the bounds l = u change with the base orientation; everything else is
  constant.
- 6..21, friction: inscribed (conservative) friction pyramid in the world frame (flat ground,
  normal +z): ``|F_x| <= a F_z`` and ``|F_y| <= a F_z`` with ``a = mu / sqrt(2)``, written as 4
  rows per contact (+-F_x - a F_z <= 0, +-F_y - a F_z <= 0). Any force inside it is inside the
  true cone ``||F_t|| <= mu F_z``.
- 22..25, normal force: ``F_z >= min_normal_force`` (upper bound infinite).

Only the values of A (balance block), l and u are updated per call (``OSQP.update(Ax=, l=, u=)``);
P and q never change. OSQP is warm-started from the previous solution, polishing is on (for this
problem the polished solution is the exact KKT solution of the active set), the termination
tolerances are tight and adaptive rho uses a fixed iteration interval, so the result does not
depend on wall-clock timing.

If the QP is not solved (e.g. primal infeasible: the CoM projection is outside the support
polygon of the four contact points, as for a strongly tilted base), nothing is raised: the
result reports the OSQP status (``StaticBalance.last``), the plan carries the even-share forces
F_even (finite, inside the friction and normal-force bounds, but not balancing the moments; the
``residuals["balance"]`` entry shows by how much) and the next call starts cold.

Plan (see ``shared.messages.Plan``)
-----------------------------------
knots ``k * dt_s`` for k = 0..N, N = round(horizon_s / dt_s) (so the horizon is N dt_s); every
knot q = [measured base position, measured (roll, pitch, yaw), nominal joints], v = 0; forces and
contact (all ones) for the N intervals; ``tau`` has :data:`TAU_ROWS` identical rows, the joint
rows of ``rnea(q, 0, 0) - sum_c J_c^T F_c`` at the nominal joints and the measured base pose.

- ``timing_ms``: qp_data (kinematics, rnea, Jacobians, OSQP update incl. refactorisation),
  qp_step (OSQP solve incl. polishing), line_search (0.0), total (the whole ``plan`` call).
- ``residuals``: primal, dual (OSQP's, multiplied by W, i.e. in newtons of the unscaled problem)
  and balance = max |rnea(q,0,0)[:6] - (J^T F)[:6]| of the forces actually in the plan [N, N m]
  (~1e-13 when solved; large when the QP was not solved and F_even was used).
- ``margins`` (negative = violated): friction = min over contacts and x/y of mu/sqrt(2) F_z -
  |F_t| (the pyramid actually imposed), torque = min over joints of TORQUE_LIMIT - |tau|,
  joint_position = min distance of the nominal joints to their limits, normal_force = min F_z -
  min_normal_force [N, N m, rad].

The Plan has no status field: the node learns whether the QP was solved from
``StaticBalance.last`` (a :class:`BalanceResult`) or from ``residuals["balance"]``.

With the default stance the QP is feasible for base tilts up to about 0.095 rad in pitch or
0.11 rad in roll (the CoM, ~0.66 m above the soles, leaves the 13.5 cm x 15.8 cm contact
rectangle shrunk by the normal-force bound); near that edge the friction rows become active
because a tilted base puts toe and heel at different heights, so opposing tangential forces can
add a moment. On an upright base the optimal tangential forces are zero.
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
from shared.robot.conventions import mujoco_to_planner
from shared.robot.layout import (CONTACTS, NC, NJ, NQ, NV, POSITION_LOWER, POSITION_UPPER,
                                 TORQUE_LIMIT)
from shared.robot.model import pinocchio_model
from shared.robot.stance import nominal_qpos

__all__ = ["StaticBalance", "BalanceResult", "TAU_ROWS", "N_ROWS", "OSQP_SETTINGS"]

TAU_ROWS = 2          #: rows of Plan.tau (knots 0 and 1, identical)
_MAX_KNOTS = 256      #: shared.messages bound on the number of knots

_NX = 3 * NC                    #: 12 force components
_R_EQ = 0                       #: first balance row (6 rows)
_R_FRIC = 6                     #: first friction row (4 per contact)
_R_FZ = _R_FRIC + 4 * NC        #: first normal-force row (1 per contact)
N_ROWS = _R_FZ + NC             #: 26 rows of A

#: OSQP settings (fixed adaptive-rho interval: no dependence on timing)
OSQP_SETTINGS = dict(verbose=False, eps_abs=1e-9, eps_rel=1e-9, eps_prim_inf=1e-6,
                     eps_dual_inf=1e-6, max_iter=4000, polishing=True, polish_refine_iter=3,
                     warm_starting=True, adaptive_rho=True, adaptive_rho_interval=25,
                     check_termination=5, scaling=10)

_SOLVED = ("solved",)
_USABLE = ("solved", "solved inaccurate")


@dataclass(frozen=True, eq=False)
class BalanceResult:
    """Outcome of one static-balance solve."""

    status: str              #: OSQP status string ("solved", "primal infeasible", ...)
    status_val: int          #: OSQP status code (osqp.SolverStatus)
    solved: bool             #: status == "solved" (the forces are the QP solution)
    forces: np.ndarray       #: (4, 3) contact forces, world frame [N]: the OSQP solution if the
                             #: status is "solved" or "solved inaccurate", else F_even
    tau: np.ndarray          #: (18,) joint torques rnea_j - (J^T F)_j [N m]
    base_residual: float     #: max |rnea(q,0,0)[:6] - (J^T F)[:6]| [N, N m]
    iterations: int
    primal_residual: float   #: OSQP primal residual, unscaled to newtons (x W)
    dual_residual: float     #: OSQP dual residual, unscaled to newtons (x W)
    qp_data_ms: float        #: kinematics, dynamics and QP update [ms]
    qp_step_ms: float        #: OSQP solve [ms]


class StaticBalance:
    """Static-balance planner: contact-force QP at the nominal joints and measured base pose."""

    def __init__(self, cfg: PlannerConfig):
        if not (cfg.dt_s > 0 and cfg.horizon_s > 0):
            raise WbmpcError(f"planner: dt_s ({cfg.dt_s}) and horizon_s ({cfg.horizon_s}) "
                             f"must be positive")
        n = int(round(cfg.horizon_s / cfg.dt_s))
        if not 1 <= n <= _MAX_KNOTS - 1:
            raise WbmpcError(f"planner: horizon_s / dt_s = {cfg.horizon_s / cfg.dt_s:.3f} gives "
                             f"{n} intervals; need 1..{_MAX_KNOTS - 1}")
        if not cfg.mu > 0:
            raise WbmpcError(f"planner: mu must be positive, got {cfg.mu}")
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

        # --- QP structure (values of the balance block filled per call)
        self._Jc = np.zeros((_NX, NV))             # stacked linear LWA Jacobians
        self._Adense = np.zeros((N_ROWS, _NX))
        mask = np.zeros((N_ROWS, _NX), dtype=bool)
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
        self._a_gather = rows * _NX + cols         # flat index into _Adense, in CSC data order
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=_NX))])
        self._A_rows, self._A_indptr = rows.astype(np.int64), indptr.astype(np.int64)

        self._l = np.full(N_ROWS, -np.inf)
        self._u = np.zeros(N_ROWS)
        self._l[_R_FZ:] = cfg.min_normal_force / self.weight
        self._u[_R_FZ:] = np.inf
        self._P = sp.identity(_NX, format="csc")
        self._qvec = -self.f_even.reshape(-1) / self.weight
        self._x_cold = self.f_even.reshape(-1) / self.weight

        # --- OSQP set up once, at the nominal stance (upright base at the origin); the
        # nominal stance must be statically feasible with these bounds
        self._solver = osqp.OSQP()
        self._cold_next = False
        self.setup_ms = 0.0
        q_up = self.pinocchio_q(qpos_nom)
        self._setup(q_up)
        self.nominal: BalanceResult = self.solve(q_up)
        if not self.nominal.solved:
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

    # ------------------------------------------------------------------ QP
    def _dynamics(self, q: np.ndarray) -> np.ndarray:
        """Fill the contact Jacobians for ``q``; return rnea(q, 0, 0) (24,)."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        for c, fid in enumerate(self._frame_ids):
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            self._Jc[3 * c:3 * c + 3] = J[:3]
        return pin.rnea(model, data, q, self._v0, self._a0).copy()

    def _qp_values(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC data of A (in the fixed pattern) and bounds l, u for gravity vector ``g``."""
        self._Adense[_R_EQ:_R_EQ + 6] = self._Jc[:, :6].T
        ax = self._Adense.ravel()[self._a_gather]
        l, u = self._l.copy(), self._u.copy()
        l[_R_EQ:_R_EQ + 6] = u[_R_EQ:_R_EQ + 6] = g[:6] / self.weight
        return ax, l, u

    def qp_matrices(self, q: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix,
                                                  np.ndarray, np.ndarray]:
        """The QP (P, q, A, l, u) in OSQP form at Pinocchio configuration ``q`` (25,).

        Variables x = F / W (F (12,) world-frame forces stacked by contact, W = m g); P is upper
        triangular CSC, A is CSC with the fixed pattern (explicit zeros kept).
        """
        g = self._dynamics(q)
        ax, l, u = self._qp_values(g)
        A = sp.csc_matrix((ax, self._A_rows.copy(), self._A_indptr.copy()), shape=(N_ROWS, _NX))
        return self._P.copy(), self._qvec.copy(), A, l, u

    def _setup(self, q: np.ndarray) -> None:
        t0 = time.perf_counter()
        P, qvec, A, l, u = self.qp_matrices(q)
        self._solver.setup(P, qvec, A, l, u, **OSQP_SETTINGS)
        self.setup_ms = 1e3 * (time.perf_counter() - t0)

    def solve(self, q: np.ndarray) -> BalanceResult:
        """Solve the force QP at Pinocchio configuration ``q`` (25,); never raises on infeasibility.

        Only the values of A, l and u are passed to OSQP (same sparsity as at setup).
        """
        t0 = time.perf_counter()
        g = self._dynamics(q)
        ax, l, u = self._qp_values(g)
        self._solver.update(Ax=ax, l=l, u=u)
        if self._cold_next:
            self._solver.warm_start(x=self._x_cold, y=np.zeros(N_ROWS))
        t1 = time.perf_counter()
        res = self._solver.solve(raise_error=False)
        t2 = time.perf_counter()

        info = res.info
        status = str(info.status)
        x = None if res.x is None else np.asarray(res.x, dtype=float)
        usable = status in _USABLE and x is not None and bool(np.all(np.isfinite(x)))
        F = (x * self.weight).reshape(NC, 3) if usable else self.f_even.copy()
        self._cold_next = status not in _SOLVED
        f = F.reshape(-1)
        base_res = float(np.max(np.abs(g[:6] - self._Jc[:, :6].T @ f)))
        tau = g[6:] - self._Jc[:, 6:].T @ f

        def _newton(v: float) -> float:   # residual of x = F / W in newtons; finite for Plan
            v = float(v) * self.weight
            return v if math.isfinite(v) else sys.float_info.max

        result = BalanceResult(
            status=status, status_val=int(info.status_val), solved=status in _SOLVED,
            forces=F, tau=tau, base_residual=base_res, iterations=int(info.iter),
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
        """Static-balance plan from ``state`` (seq = 0; the node sets it).

        Never raises on an infeasible QP: check ``self.last.solved`` / ``self.last.status``.
        """
        t0 = time.perf_counter()
        qpos = np.asarray(state.q, dtype=float)
        r = self.solve(self.pinocchio_q(qpos))
        qp_planner, _ = mujoco_to_planner(qpos, np.asarray(state.v, dtype=float))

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
                     "balance": r.base_residual}
        timing = {"qp_data": r.qp_data_ms, "qp_step": r.qp_step_ms, "line_search": 0.0,
                  "total": 1e3 * (time.perf_counter() - t0)}
        return Plan(seq=0, t_ns=int(state.t_ns), mode="static", backend="osqp",
                    knots_s=self._knots, q=q, v=self._v, tau=tau, forces=forces,
                    contact=self._contact, timing_ms=timing, residuals=residuals,
                    margins=margins)
