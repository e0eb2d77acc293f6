"""Transcription of the whole-body NMPC (paper II-B) into the NLP (12) and its QP data (13).

Decision variables (2), z = [x_0 .. x_N, F_0 .. F_{N-1}, tau_0, tau_1] with x_k = (q_k, v_k),
q = [p, Theta (roll, pitch, yaw), q_j] (24), v = [v_b world linear, world angular, q_dot_j] (24),
F_k the 4 contact forces (12, world), torques only at k = 0, 1. For N = 32: 2004 variables.

Constraints G(z) with bounds L <= G <= U, rows in this order:
- initial state (1b): x_0 = x_hat (48 rows);
- per stage k = 0..N-1 (``STAGE_ROWS`` rows each, one generated function mapped over k):
  integration q_k+1 = q_k + dt_k B(Theta_k) v_k+1 (24) (semi-implicit Euler by default; the
  paper's trapezoidal rule (3) with ``integration: trapezoidal``: see ``_stage_functions``), base rows of RNEA with contacts (4) with
  finite-difference accelerations (5) (6), swing forces zero (6) (12), friction cone as an
  inscribed pyramid (7) (16), contact heights at knot k+1 (8) (4), tangential contact velocity at
  knot k+1 in stance (9) (8: per foot toe x, y and, with the toe also in stance, only the heel's
  velocity normal to the foot axis, else the heel's x, y: no linearly dependent rows),
  self-collision (10) at knot k+1 (``collision``: simple, 2 rows: right heel and toe vs a plane on
  the left foot; full, 19 rows: the sphere pairs; see ``nmpc/collision.py``; with
  ``collision_method: barrier`` these rows are unbounded and a relaxed barrier in the cost stands
  for them, ``nmpc/barrier.py``);
- joint rows of (4) at k = 0, 1: tau_k = RNEA_j - J_j^T F (36);
- with ``cbf``: the control barrier function (11) at k = 0, one row per collision row, linear in
  (v_0, v_1) with coefficients from the state x_0 (``collision.cbf_row``);
- box limits: q_j and q_dot_j at knots 1..N, tau_0, tau_1.
The contact sequence enters (6), (7) and (9) as parameters theta in {0, 1} multiplying the rows,
so the sparsity never changes.

QP scaling: ``Formulation.scaling`` gives diagonal column and row scalings (forces in units of
about m g, torques in tens of N m, RNEA rows divided by m g) under which the solver hands the QP to
OSQP, so that its rows and columns are O(1) before OSQP's own equilibration.

Cost: least squares on linear residuals S z - r(theta) (velocity command, height, orientation,
regularisation, torque change); its Gauss-Newton Hessian P = S^T W S is constant.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
import scipy.sparse as sp

from shared.config import NmpcConfig
from shared.errors import ConfigError, FormulationError
from shared.robot.layout import CONTACTS, NC, NJ, NV, POSITION_LOWER, POSITION_UPPER, TORQUE_LIMIT, \
    VELOCITY_LIMIT
from services.planner.nmpc import collision
from services.planner.nmpc.model import CasadiRobot

NX = 2 * NV               #: state size (q, v)
NF = 3 * NC               #: contact force components per stage
N_TAU = 2                 #: stages with joint torques
N_STAGE_IN = 2 * NX + NF  #: stage inputs (q_k, v_k, q_k+1, v_k+1, F_k)
N_STAGE_PAR = 14          #: dt, theta (4), z_ref (4), theta at knot k+1 (4), mu

# stage row blocks: (name, rows, kind) where kind 'eq' is == 0 and 'ineq' is >= 0
STAGE_BLOCKS = (("dynamics", 24, "eq"), ("id_base", 6, "eq"), ("swing_force", 12, "eq"),
                ("friction", 16, "ineq"), ("contact_height", 4, "eq"), ("contact_velocity", 8, "eq"),
                ("collision", 2, "ineq"))
STAGE_ROWS = sum(b[1] for b in STAGE_BLOCKS)     #: with the simple collision model


def stage_blocks(collision_model: str = "simple") -> tuple[tuple[str, int, str], ...]:
    """The stage row blocks with ``collision_model``'s number of collision rows."""
    n = collision.n_rows(collision_model)
    return tuple((name, n if name == "collision" else rows, kind) for name, rows, kind in STAGE_BLOCKS)


@functools.lru_cache(maxsize=8)
def _stage_functions(robot: CasadiRobot, foot_distance_min: float, integration: str = "semi_implicit",
                     collision_model: str = "simple"):
    """Stage residual g_k(w_k, p_k) and its Jacobian dg_k/dw_k, plus the torque rows (built once per
    process and argument set: the Functions are immutable)."""
    w = ca.SX.sym("w", N_STAGE_IN)
    p = ca.SX.sym("p", N_STAGE_PAR)
    q0, v0, q1, v1, F = w[0:NV], w[NV:NX], w[NX:NX + NV], w[NX + NV:2 * NX], w[2 * NX:]
    dt, theta, zref, theta1, mu = p[0], p[1:5], p[5:9], p[9:13], p[13]
    B0 = robot.B(q0[3:6])
    # integration: semi-implicit (symplectic) Euler q_k+1 = q_k + dt B(Theta_k) v_k+1 instead of
    # the paper's trapezoidal rule (3). With (3), x_0 = x_hat and the contact heights (8) fixed at
    # every knot, the vertical velocity of each contact obeys v_k+1 = 2 (z_k+1 - z_k) / dt - v_k:
    # any mismatch between the measured and the planned velocity (or height) at k = 0 rings
    # through the whole horizon as an undamped +-, +- oscillation of the legs (huge finite-
    # difference accelerations in (4)), the QPs become nearly infeasible and OSQP's duals grow
    # without bound in closed loop. With this rule the mismatch is absorbed in the first interval.
    # ``integration: trapezoidal`` (config) keeps the paper's rule for comparison.
    if integration == "trapezoidal":
        dyn = q1 - q0 - 0.5 * dt * ca.mtimes(B0, v0 + v1)
    elif integration == "semi_implicit":
        dyn = q1 - q0 - dt * ca.mtimes(B0, v1)
    else:
        raise ConfigError(f"planner.nmpc.integration {integration!r}: valid rules trapezoidal, semi_implicit")
    vdot = (v1 - v0) / dt
    tau = robot.rnea_with_contacts(q0, v0, vdot, F)
    swing = ca.vertcat(*[(1 - theta[c]) * F[3 * c:3 * c + 3] for c in range(NC)])
    mu_eff = mu / np.sqrt(2.0)
    fric = []
    for c in range(NC):
        fx, fy, fz = F[3 * c], F[3 * c + 1], F[3 * c + 2]
        fric += [theta[c] * (mu_eff * fz - fx), theta[c] * (mu_eff * fz + fx),
                 theta[c] * (mu_eff * fz - fy), theta[c] * (mu_eff * fz + fy)]
    P1 = robot.contact_positions(q1)                       # (3, 4) at knot k+1
    height = ca.vertcat(*[P1[2, c] - zref[c] for c in range(NC)])
    # tangential contact velocity (9). With both points of a foot in stance, the four rows (toe and
    # heel, x and y) are linearly dependent: for any rigid motion of the foot the velocities of
    # the two points have the same component along the heel-to-toe direction. Keep 3 rows then:
    # the toe's x, y and the heel's velocity normal to the foot axis (in the ground plane);
    # with the heel alone in stance, the heel's x, y. Always 4 rows per foot (fixed sparsity).
    vel = []
    for side in ("left", "right"):
        it, ih = CONTACTS.index(f"{side}_toe"), CONTACTS.index(f"{side}_heel")
        vt = ca.mtimes(robot.contact_jacobian(f"{side}_toe")(q1)[0:2, :], v1)
        vh = ca.mtimes(robot.contact_jacobian(f"{side}_heel")(q1)[0:2, :], v1)
        axis = P1[0:2, it] - P1[0:2, ih]
        normal = ca.vertcat(-axis[1], axis[0]) / ca.norm_2(axis)
        th_t, th_h = theta1[it], theta1[ih]
        vel += [th_t * vt[0], th_t * vt[1],
                th_h * ((1 - th_t) * vh[0] + th_t * ca.dot(normal, vh)), th_h * (1 - th_t) * vh[1]]
    vel = ca.vertcat(*vel)
    coll = collision.distances(robot, q1, collision_model, foot_distance_min, P=P1)
    g = ca.vertcat(dyn, tau[0:6], swing, ca.vertcat(*fric), height, vel, coll)
    assert g.shape[0] == sum(b[1] for b in stage_blocks(collision_model))
    stage_g = ca.Function("stage_g", [w, p], [g], {"cse": True})
    stage_j = ca.Function("stage_j", [w, p], [g, ca.jacobian(g, w)], {"cse": True})
    # torque rows at k = 0, 1: tau_k - RNEA_j(q_k, v_k, vdot_k, F_k) = 0
    wt = ca.SX.sym("wt", NV + NV + NV + NF + NJ)
    qt, vt, vt1, Ft, taut = (wt[0:NV], wt[NV:2 * NV], wt[2 * NV:3 * NV], wt[3 * NV:3 * NV + NF],
                             wt[3 * NV + NF:])
    dtt = ca.SX.sym("dt")
    gt = taut - robot.rnea_with_contacts(qt, vt, (vt1 - vt) / dtt, Ft)[6:]
    tau_g = ca.Function("tau_g", [wt, dtt], [gt], {"cse": True})
    tau_j = ca.Function("tau_j", [wt, dtt], [gt, ca.jacobian(gt, wt)], {"cse": True})
    return stage_g, stage_j, tau_g, tau_j


@dataclass(frozen=True)
class Layout:
    """Index layout of z and of the constraint rows for horizon N (the derived sizes are computed
    once: the stagewise map reads them tens of thousands of times while it is built)."""

    n: int
    blocks: tuple = STAGE_BLOCKS    #: stage row blocks (``stage_blocks``)
    n_cbf: int = 0                  #: CBF rows at k = 0 (0: none)

    @cached_property
    def stage_rows(self) -> int:
        return sum(b[1] for b in self.blocks)

    def block(self, name: str) -> tuple[int, int]:
        """(first, end) local row of block ``name`` in a stage."""
        a = 0
        for nm, rows, _ in self.blocks:
            if nm == name:
                return a, a + rows
            a += rows
        raise FormulationError(f"no stage row block {name!r}")

    @cached_property
    def n_z(self) -> int:
        return NX * (self.n + 1) + NF * self.n + NJ * N_TAU

    def q(self, k: int) -> slice:
        return slice(NX * k, NX * k + NV)

    def v(self, k: int) -> slice:
        return slice(NX * k + NV, NX * (k + 1))

    def x(self, k: int) -> slice:
        return slice(NX * k, NX * (k + 1))

    @cached_property
    def f0(self) -> int:
        return NX * (self.n + 1)

    def F(self, k: int) -> slice:
        return slice(self.f0 + NF * k, self.f0 + NF * (k + 1))

    @cached_property
    def t0(self) -> int:
        return self.f0 + NF * self.n

    def tau(self, k: int) -> slice:
        return slice(self.t0 + NJ * k, self.t0 + NJ * (k + 1))

    # rows
    @cached_property
    def r_stage(self) -> int:
        return NX

    @cached_property
    def r_tau(self) -> int:
        return NX + self.stage_rows * self.n

    @cached_property
    def r_cbf(self) -> int:
        return self.r_tau + NJ * N_TAU

    @cached_property
    def r_box(self) -> int:
        return self.r_cbf + self.n_cbf

    @cached_property
    def n_box(self) -> int:
        return 2 * NJ * self.n + NJ * N_TAU

    @cached_property
    def n_rows(self) -> int:
        return self.r_box + self.n_box

    def stage_columns(self, k: int) -> np.ndarray:
        """Global z indices of stage k's inputs w_k = (q_k, v_k, q_k+1, v_k+1, F_k)."""
        return np.r_[np.arange(NX * k, NX * (k + 2)), np.arange(self.F(k).start, self.F(k).stop)]

    def tau_columns(self, k: int) -> np.ndarray:
        return np.r_[np.arange(self.q(k).start, self.v(k).stop), np.arange(self.v(k + 1).start,
                     self.v(k + 1).stop), np.arange(self.F(k).start, self.F(k).stop),
                     np.arange(self.tau(k).start, self.tau(k).stop)]

    def box_columns(self) -> np.ndarray:
        cols = [np.arange(self.q(k).start + 6, self.q(k).stop) for k in range(1, self.n + 1)]
        cols += [np.arange(self.v(k).start + 6, self.v(k).stop) for k in range(1, self.n + 1)]
        cols += [np.arange(self.tau(k).start, self.tau(k).stop) for k in range(N_TAU)]
        return np.concatenate(cols)


def stage_bounds(blocks=STAGE_BLOCKS) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for _, rows, kind in blocks:
        lo.append(np.zeros(rows))
        hi.append(np.zeros(rows) if kind == "eq" else np.full(rows, np.inf))
    return np.concatenate(lo), np.concatenate(hi)


def box_bounds(n: int) -> tuple[np.ndarray, np.ndarray]:
    lo = np.concatenate([np.tile(POSITION_LOWER, n), np.tile(-VELOCITY_LIMIT, n), np.tile(-TORQUE_LIMIT, N_TAU)])
    hi = np.concatenate([np.tile(POSITION_UPPER, n), np.tile(VELOCITY_LIMIT, n), np.tile(TORQUE_LIMIT, N_TAU)])
    return lo, hi


COST_TERMS = ("velocity", "yaw_rate", "height", "roll_pitch", "yaw", "base_velocity", "posture",
              "joint_velocity", "force", "torque", "torque_change", "regularization")


class Cost:
    """Linear residuals S z - r with weights W: cost = 1/2 sum W (S z - r)^2, keyed by term."""

    def __init__(self, lay: Layout, weights: dict[str, float]):
        rows, cols, term = [], [], []
        self.slices: dict[str, slice] = {}
        n = lay.n

        def add(name, idx):
            start = len(rows)
            rows.extend(range(start, start + len(idx)))
            cols.extend(idx)
            self.slices[name] = slice(start, start + len(idx))
            term.extend([name] * len(idx))

        knots = range(1, n + 1)
        add("velocity", [lay.v(k).start + i for k in knots for i in (0, 1)])
        add("yaw_rate", [lay.v(k).start + 5 for k in knots])
        add("height", [lay.q(k).start + 2 for k in knots])
        add("roll_pitch", [lay.q(k).start + i for k in knots for i in (3, 4)])
        add("yaw", [lay.q(k).start + 5 for k in knots])
        add("base_velocity", [lay.v(k).start + i for k in knots for i in (2, 3, 4)])
        add("posture", [lay.q(k).start + 6 + j for k in knots for j in range(NJ)])
        add("joint_velocity", [lay.v(k).start + 6 + j for k in knots for j in range(NJ)])
        add("force", list(range(lay.f0, lay.t0)))
        add("torque", list(range(lay.t0, lay.n_z)))
        add("torque_change", list(range(lay.tau(0).start, lay.tau(0).stop)))
        add("regularization", list(range(lay.n_z)))
        self.n_res = len(rows)
        self.S = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(self.n_res, lay.n_z))
        self.w = np.array([weights[t] for t in term])
        self.P = (self.S.T @ sp.diags(self.w) @ self.S).tocsc()
        self.r = np.zeros(self.n_res)
        # S selects one entry of z per residual: S z = z[cols], S^T v = bincount(cols, v) (the tick
        # calls these several times; index arithmetic instead of sparse products)
        self._cols = np.asarray(cols, dtype=np.int64)
        self._n_z = lay.n_z

    def _residuals(self, z: np.ndarray) -> np.ndarray:
        return z[self._cols] - self.r

    def gradient(self, z: np.ndarray) -> np.ndarray:
        return np.bincount(self._cols, weights=self.w * self._residuals(z), minlength=self._n_z)

    def terms(self, z: np.ndarray) -> dict[str, float]:
        e = self._residuals(z)
        we = self.w * e * e
        return {name: 0.5 * float(we[s].sum()) for name, s in self.slices.items()}

    def value(self, z: np.ndarray) -> float:
        e = self._residuals(z)
        return 0.5 * float(np.dot(self.w * e, e))


@dataclass(frozen=True)
class _Symbolic:
    stage: tuple            #: (stage_g, stage_j, tau_g, tau_j)
    cbf_terms: ca.Function | None
    distances: ca.Function | None
    mapped: tuple           #: stage_g, stage_j over the n stages, tau_g, tau_j over the N_TAU stages


@functools.lru_cache(maxsize=16)
def _symbolic(robot: CasadiRobot, foot_distance_min: float, integration: str, collision_model: str,
              cbf: bool, n: int) -> _Symbolic:
    """The formulation's CasADi Functions for these arguments, built once per process (~1.5 s of
    symbolic work for N 32): Functions are immutable, so every Formulation of the same arguments
    shares them, and ``codegen.load`` then finds their library without generating the C again."""
    stage = _stage_functions(robot, foot_distance_min, integration, collision_model)
    cbf_terms = collision.cbf_function(robot, collision_model, foot_distance_min) if cbf else None
    distances = None if cbf else collision.distance_function(robot, collision_model, foot_distance_min)
    g, j, tg, tj = stage
    mapped = (g.map("stage_g_map", "serial", n, [], []), j.map("stage_j_map", "serial", n, [], []),
              tg.map("tau_g_map", "serial", N_TAU, [], []), tj.map("tau_j_map", "serial", N_TAU, [], []))
    return _Symbolic(stage, cbf_terms, distances, mapped)


class Formulation:
    """The NLP for horizon N: generated derivatives, sparsity, bounds and cost structure."""

    def __init__(self, robot: CasadiRobot, cfg: NmpcConfig, n: int):
        self.cfg = cfg
        self.collision = cfg.collision
        self.blocks = stage_blocks(cfg.collision)
        self.n_coll = collision.n_rows(cfg.collision)
        self.lay = Layout(n, self.blocks, self.n_coll if cfg.cbf else 0)
        sym = _symbolic(robot, cfg.foot_distance_min, cfg.integration, cfg.collision, cfg.cbf, n)
        self.stage_g, self.stage_j, self.tau_g, self.tau_j = sym.stage
        #: (q, v) -> (h, J_h, J_h_dot v) of the collision rows, for the CBF (compiled on its own)
        self.cbf_terms = sym.cbf_terms
        #: q -> (h, dh/dq) of the collision rows, for h at the start state when there is no CBF (whose
        #: terms have it): the rows' bounds (``Nmpc._relax_bounds``; compiled on its own)
        self.distances = sym.distances
        self.functions = list(sym.mapped)
        w = {name: getattr(cfg.weights, name) for name in COST_TERMS}
        self.cost = Cost(self.lay, w)
        lo_s, hi_s = stage_bounds(self.blocks)
        lo_b, hi_b = box_bounds(n)
        L = self.lay
        self.lower = np.concatenate([np.zeros(NX), np.tile(lo_s, n), np.zeros(NJ * N_TAU), np.zeros(L.n_cbf), lo_b])
        self.upper = np.concatenate([np.zeros(NX), np.tile(hi_s, n), np.zeros(NJ * N_TAU),
                                     np.full(L.n_cbf, np.inf), hi_b])
        assert len(self.lower) == L.n_rows
        a, b = L.block("collision")
        #: the rows on q_k alone at knots 1..N that the stance can hold violated (``Nmpc._relax_bounds``):
        #: the collision block of every stage (stage-major) and the joint position limits (knot-major)
        self.collision_rows = (L.r_stage + L.stage_rows * np.arange(n)[:, None] + np.arange(a, b)[None, :]).reshape(-1)
        self.joint_position_rows = L.r_box + np.arange(NJ * n)
        if cfg.collision_method == "barrier":     # (10) leaves the constraints for the cost (nmpc/barrier.py)
            self.lower[self.collision_rows] = -np.inf
            self.upper[self.collision_rows] = np.inf
        self._box_cols = L.box_columns()

    def cbf_sparsity(self) -> tuple[np.ndarray, np.ndarray]:
        """Global (rows, cols) of the CBF rows' nonzeros, in the value order of ``cbf_values``:
        per row, the structural nonzeros of J_h on v_0, then the same on v_1."""
        L = self.lay
        if not L.n_cbf:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        r, c = self.cbf_terms.sparsity_out(1).get_triplet()
        r, c = np.array(r, dtype=np.int64), np.array(c, dtype=np.int64)
        self._cbf_rc = (r, c)
        rows = np.concatenate([L.r_cbf + r, L.r_cbf + r])
        cols = np.concatenate([L.v(0).start + c, L.v(1).start + c])
        return rows, cols

    def cbf_values(self, h: np.ndarray, J: np.ndarray, jdot_v: np.ndarray, dt0: float) -> tuple[np.ndarray, np.ndarray]:
        """(A values in ``cbf_sparsity`` order, the rows' constants c) of the CBF at x_0's terms
        (``J`` dense (m, nv))."""
        A_v0, A_v1, c = collision.cbf_row(h, J, jdot_v, dt0, self.cfg.cbf_alpha1, self.cfg.cbf_alpha2)
        r, cc = self._cbf_rc
        return np.concatenate([A_v0[r, cc], A_v1[r, cc]]), c

    def sparsity(self, stage_j_sp: tuple[np.ndarray, np.ndarray], tau_j_sp: tuple[np.ndarray, np.ndarray]):
        """Global (rows, cols) of every A nonzero: [init | stages | tau rows | CBF rows | box], value order."""
        L = self.lay
        rows = [np.arange(NX)]
        cols = [np.arange(NX)]
        r, c = stage_j_sp           # mapped: columns k * N_STAGE_IN + local
        k = c // N_STAGE_IN
        local = c % N_STAGE_IN
        colmap = np.stack([L.stage_columns(i) for i in range(L.n)])
        rows.append(L.r_stage + k * L.stage_rows + r)
        cols.append(colmap[k, local])
        n_tau_in = 3 * NV + NF + NJ
        r, c = tau_j_sp
        k = c // n_tau_in
        local = c % n_tau_in
        tmap = np.stack([L.tau_columns(i) for i in range(N_TAU)])
        rows.append(L.r_tau + k * NJ + r)
        cols.append(tmap[k, local])
        r, c = self.cbf_sparsity()
        rows.append(r)
        cols.append(c)
        rows.append(L.r_box + np.arange(L.n_box))
        cols.append(self._box_cols)
        return np.concatenate(rows), np.concatenate(cols)

    @property
    def box_columns(self) -> np.ndarray:
        """The z index of every box row, in row order."""
        return self._box_cols

    def box_values(self, z: np.ndarray) -> np.ndarray:
        return z[self._box_cols]

    def scaling(self, weight: float, force_scale: float, torque_scale: float,
                joint_velocity_scale: float, cbf_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Diagonal QP scaling (D (n_z,), E (n_rows,)): the QP is solved in d = D d_tilde with rows E A.

        Columns: contact forces in units of ``force_scale`` [N], torques in ``torque_scale`` [N m],
        joint rates in ``joint_velocity_scale`` [rad/s]; positions, angles and base velocities as
        they are (~0.1..1). Rows: the RNEA base rows are divided by the weight ``weight`` [N] (they
        are in N and N m), the torque rows and torque bounds by ``torque_scale``, the force rows
        (swing, friction) by ``force_scale``, the initial-state rows by D (so that they read
        d_tilde = ...) and the joint-rate bounds by ``joint_velocity_scale``: every column and row
        of E A D is then O(1) before OSQP's own equilibration. The CBF rows (m/s^2, coefficients
        ~ J_h / dt_0) are multiplied by ``cbf_scale`` (the solver passes ``cbf_row_scale`` times the
        nominal dt). The full
        model's sphere distances are in units of ``collision_distance_scale`` [m]: with 20 ADMM
        iterations (primal residuals ~0.05 in these units) distances in metres were violated by
        2-4 cm in the plans.
        """
        L = self.lay
        D = np.ones(L.n_z)
        for k in range(L.n + 1):
            D[L.v(k).start + 6:L.v(k).stop] = joint_velocity_scale
        D[L.f0:L.t0] = force_scale
        D[L.t0:] = torque_scale
        E = np.ones(L.n_rows)
        E[:NX] = 1.0 / D[:NX]
        stage = np.ones(L.stage_rows)
        a = 0
        for name, rows, _ in self.blocks:
            if name == "id_base":
                stage[a:a + rows] = 1.0 / weight
            elif name in ("swing_force", "friction"):
                stage[a:a + rows] = 1.0 / force_scale
            elif name == "collision" and self.collision == "full":
                stage[a:a + rows] = 1.0 / self.cfg.collision_distance_scale
            a += rows
        E[L.r_stage:L.r_tau] = np.tile(stage, L.n)
        E[L.r_tau:L.r_cbf] = 1.0 / torque_scale
        E[L.r_cbf:L.r_box] = cbf_scale
        E[L.r_box:] = 1.0 / D[self._box_cols]
        return D, E
