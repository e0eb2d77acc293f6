"""The NMPC planner: one SQP iteration per tick (paper II-C, II-D2).

Per tick: gait schedule and knot times for the horizon from t0; warm start = previous solution
shifted to the new knot times (or the static-balance plan on the first tick and after a failure),
x_0 = measured state; linearise (generated C); QP (13) with the constant Gauss-Newton Hessian
(plus, with ``collision_method: barrier``, the penalty's Gauss-Newton blocks, ``nmpc/barrier.py``),
solved by a QP backend (``nmpc/backends/``, ``qp_backend``: OSQP or Riccati-ADMM) with a fixed number of ADMM
iterations (no early termination), warm-started in the dual; a filter line search on cost and
constraint violation; the plan. With
``planner.nmpc.qp_backend: riccati`` the same QP is solved in its stagewise form by ADMM with a
Riccati x-update (``backends.riccati.RiccatiBackend``) instead of OSQP.

The QP is solved in scaled variables (``Formulation.scaling``: forces in units of ~m g, torques
in tens of N m, RNEA rows divided by m g), see ``backends.osqp.OsqpBackend``.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from shared.config import PlannerConfig
from shared.errors import FormulationError
from shared.messages import Plan, State, VelocityCommand
from shared.robot.conventions import mujoco_to_planner
from shared.robot.layout import NC, NJ, NV, POSITION_LOWER, POSITION_UPPER, TORQUE_LIMIT, \
    VELOCITY_LIMIT
from shared.robot.stance import nominal_qpos
from services.planner.nmpc import codegen, collision
from services.planner.nmpc.backends.osqp import OsqpBackend
from services.planner.nmpc.backends.riccati import RiccatiBackend
from services.planner.nmpc.barrier import CollisionBarrier
from services.planner.nmpc.formulation import N_STAGE_IN, N_STAGE_PAR, N_TAU, NF, NX, Formulation
from services.planner.nmpc.capture import CapturePoint
from services.planner.nmpc.command import CommandRamp
from services.planner.nmpc.gait import Gait, schedule
from services.planner.nmpc.model import default_robot
from services.planner.nmpc.posture import PostureTable
from services.planner.nmpc.stagewise_map import NmpcStagewise
from services.planner.static_balance import StaticBalance

GRAVITY = 9.81


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``np.interp`` of every column of ``fp`` (len(xp), m) at ``x``: linear, held at the ends."""
    j = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, len(xp) - 2)
    w = np.clip((x - xp[j]) / (xp[j + 1] - xp[j]), 0.0, 1.0)[:, None]
    return fp[j] + (fp[j + 1] - fp[j]) * w



#: the NMPC's counters (``Nmpc.stats``, in the planner's diag)
STATS = ("resets", "line_search_rejected", "collision_relaxed", "joint_limits_relaxed", "push_steps")

#: the standing torque reference (static balance at the measured stance) is re-solved this often [s]
TORQUE_REFERENCE_PERIOD_S = 0.1


class Nmpc:
    """Whole-body NMPC: ``plan(state, command) -> Plan``."""

    mode = "nmpc"

    def __init__(self, cfg: PlannerConfig):
        self.cfg = cfg
        nc = cfg.nmpc
        self.n = int(round(cfg.horizon_s / cfg.dt_s))
        self.dt = cfg.dt_s
        self.robot = default_robot()
        self.form = Formulation(self.robot, nc, self.n)
        self.lay = self.form.lay
        t0 = time.monotonic()
        suffix = "" if nc.collision == "simple" else f"_{nc.collision}"
        fns, self.compile_s = codegen.load(self.form.functions, f"nmpc_N{self.n}{suffix}")
        self.f_stage_g, self.f_stage_j = fns["stage_g_map"], fns["stage_j_map"]
        self.f_tau_g, self.f_tau_j = fns["tau_g_map"], fns["tau_j_map"]
        self.f_cbf = None
        if self.form.cbf_terms is not None:
            cfns, secs = codegen.load([self.form.cbf_terms], f"nmpc_cbf_{nc.collision}")
            self.f_cbf = cfns["cbf_terms"]
            self.compile_s += secs
            J_rc = self.f_cbf.sparsity_out(1)
            self._cbf_J = np.zeros((self.form.n_coll, NV))
            self._cbf_J_idx = J_rc
        self.f_h = None
        if self.form.distances is not None:
            hfns, secs = codegen.load([self.form.distances], f"nmpc_h_{nc.collision}")
            self.f_h = hfns["collision_h"]
            self.compile_s += secs
        self.h0 = np.zeros(self.form.n_coll)     #: the collision rows at the last plan's start state
        self.build_s = time.monotonic() - t0
        self.gait = Gait(nc.gait)
        self.ramp = CommandRamp(nc.command_accel, nc.command_yaw_accel)
        self.capture = CapturePoint()
        self.static = StaticBalance(cfg)
        self.mass = self.static.mass
        q_nom_mj = nominal_qpos(cfg.stance)
        self.q_nom_j = q_nom_mj[7:].copy()
        self.posture = PostureTable.of(cfg.stance)
        # sparsity of A and the permutation from our value order to CSC order
        rows, cols = self.form.sparsity(self.f_stage_j.sparsity_out(1), self.f_tau_j.sparsity_out(1))
        L = self.lay
        nnz = len(rows)
        A = sp.coo_matrix((np.arange(1, nnz + 1, dtype=float), (rows, cols)), shape=(L.n_rows, L.n_z)).tocsc()
        A.sort_indices()
        self.perm = A.data.astype(np.int64) - 1
        assert len(self.perm) == nnz and len(np.unique(self.perm)) == nnz
        self.A = A
        self.vals = np.zeros(nnz)
        self.vals[:NX] = 1.0                                   # initial state rows
        self.vals[nnz - L.n_box:] = 1.0                         # box rows
        self._vals0 = self.vals.copy()
        self._n_init = NX
        self._n_stage_nz = len(self.f_stage_j.outputs[1])
        self._n_tau_nz = len(self.f_tau_j.outputs[1])
        self._n_cbf_nz = len(self.form.cbf_sparsity()[0])
        A.data[:] = self.vals[self.perm]
        # the CBF rows at x_0: G_cbf = A_v0 v_0 + A_v1 v_1 + c (set per tick by ``_set_cbf``)
        m_cbf = L.n_cbf
        self._cbf_A0, self._cbf_A1, self._cbf_c = np.zeros((m_cbf, NV)), np.zeros((m_cbf, NV)), np.zeros(m_cbf)
        self._cbf_nz = np.zeros(self._n_cbf_nz)
        D, E = self.form.scaling(self.static.weight, nc.force_scale, nc.torque_scale,
                                 nc.joint_velocity_scale, cbf_scale=self.dt * nc.cbf_row_scale)
        self.qp_scale = (D, E)                                  #: QP units: d = D d_tilde, rows E
        #: the relaxed-barrier penalty on the collision rows (``collision_method: barrier``), else None
        self.barrier = self._collision_barrier(rows, cols) if nc.collision_method == "barrier" else None
        hess_cols = None if self.barrier is None else self.barrier.q_cols
        if nc.qp_backend == "riccati":
            self.backend = RiccatiBackend(L, self.form.cost.P, A, self.form.box_columns, self.dt, nc.admm_iters,
                                          nc.osqp_rho, nc.osqp_sigma, nc.osqp_alpha, D, E, hess_cols=hess_cols,
                                          scaling=nc.riccati_scaling, single=nc.riccati_precision == "single")
        else:
            self._new_osqp = lambda: OsqpBackend(self.form.cost.P, A, self.form.lower, self.form.upper,
                                                 nc.admm_iters, nc.osqp_rho, nc.osqp_sigma, nc.osqp_alpha, D,
                                                 E, nc.osqp_scaling, hess_cols=hess_cols)
            self.backend = self._new_osqp()
        self.z: np.ndarray | None = None
        self.knots_prev: np.ndarray | None = None
        self.t0_prev = 0.0
        self.tau0_prev = np.zeros(NJ)
        self.stats = dict.fromkeys(STATS, 0)
        #: this tick's constraint bounds: the formulation's, with the collision and joint position rows
        #: that the start state violates relaxed (``_relax_bounds``)
        self.lower = self.form.lower.copy()
        self.upper = self.form.upper.copy()
        self._tau_ref, self._tau_ref_t = self.static.nominal.tau, None   # ``_torque_reference``
        self._tau_in_idx = np.concatenate([np.r_[np.arange(L.x(k).start, L.x(k).stop), np.arange(L.v(k + 1).start,
                                           L.v(k + 1).stop), np.arange(L.F(k).start, L.F(k).stop),
                                           np.arange(L.tau(k).start, L.tau(k).stop)] for k in range(N_TAU)])
        self.params = np.zeros((self.n, N_STAGE_PAR))
        self.tau_dt = np.zeros(N_TAU)
        self.last_violation = 0.0
        self._iterations_next = 1          # SQP iterations of the next tick (not the first): take_over
        groups = collision.row_groups(nc.collision)
        self._groups = tuple(dict.fromkeys(groups))
        self._group_cols = {g: np.array([i for i, x in enumerate(groups) if x == g]) for g in self._groups}

    def _collision_barrier(self, rows: np.ndarray, cols: np.ndarray) -> CollisionBarrier:
        """The barrier on the collision rows, located in A's nonzeros (value order ``rows``,
        ``cols``): each row of stage k reads q_k+1 only (checked)."""
        L, n, m = self.lay, self.n, self.form.n_coll
        crow = self.form.collision_rows.reshape(n, m)
        sel = np.flatnonzero(np.isin(rows, crow))
        k = (rows[sel] - L.r_stage) // L.stage_rows
        i = rows[sel] - crow[k, 0]
        c = cols[sel] - np.array([L.q(j + 1).start for j in range(n)])[k]
        if np.any(c < 0) or np.any(c >= NV):
            raise FormulationError("a collision row reads more than q_k+1: the barrier's blocks would miss it")
        ucols = np.unique(c)
        positions = np.full((n, m, len(ucols)), -1, dtype=np.int64)
        positions[k, i, np.searchsorted(ucols, c)] = sel
        q_cols = np.array([L.q(j + 1).start for j in range(n)])[:, None] + ucols[None, :]
        nc = self.cfg.nmpc
        return CollisionBarrier(crow, q_cols, positions, nc.barrier_mu, nc.barrier_delta)

    def stagewise_map(self, hess_cols: np.ndarray | None = None) -> NmpcStagewise:
        """QP (13) of this planner as a stagewise QP (``nmpc.stagewise_map``), in its QP units: what the
        Riccati backend solves, for benches and tests whatever the backend in use."""
        D, E = self.qp_scale
        return NmpcStagewise(self.lay, self.A, self.form.cost.P.diagonal(), D, E, self.form.box_columns,
                             self.dt, hess_cols)

    def reset(self) -> "Nmpc":
        """Back to the state just after construction: no warm start, gait, references or counters
        of earlier plans (the static balance's OSQP set up afresh, as built); the generated code,
        the formulation and the QP backend's structures are kept. A reset solver plans exactly as a
        new one (bit for bit, ``tests/test_campaign.py``, ``tests/test_planner_step.py``), without
        the seconds of set-up, and without the memory a rebuild costs (~26-52 MB per rebuild: the
        new one was built while the old one was alive, and glibc keeps the freed heap). For a new
        episode (the stack's clock went back) and for a campaign worker's next run."""
        self.gait = Gait(self.cfg.nmpc.gait)
        self.ramp.reset()
        self.static.reset()
        self.vals[:] = self._vals0
        self.A.data[:] = self.vals[self.perm]
        if self.backend.name == "osqp":   # OSQP's state (scaling, factorisation) comes from every update
            self.backend = self._new_osqp()   # since its set-up: a new one, set up as at construction
        else:
            self.backend.reset()
        self.form.cost.r[:] = 0.0
        self.z = None
        self.knots_prev = None
        self.t0_prev = 0.0
        self.tau0_prev = np.zeros(NJ)
        self.stats = dict.fromkeys(STATS, 0)
        self.lower[:] = self.form.lower
        self.upper[:] = self.form.upper
        self._tau_ref, self._tau_ref_t = self.static.nominal.tau, None
        self.params[:] = 0.0
        self.tau_dt[:] = 0.0
        self.last_violation = 0.0
        self._iterations_next = 1
        return self

    # ------------------------------------------------------------------ problem size
    @property
    def size(self) -> dict[str, int]:
        return {"n_variables": self.lay.n_z, "n_constraints": self.lay.n_rows,
                "nnz": int(self.A.nnz + self.form.cost.P.nnz)}

    # ------------------------------------------------------------------ guesses
    def _static_guess(self, q_meas: np.ndarray, state: State) -> np.ndarray:
        L = self.lay
        res = self.static.solve(self.static.pinocchio_q(state.q))
        z = np.zeros(L.n_z)
        q = q_meas.copy()
        q[6:] = self.q_nom_j
        for k in range(self.n + 1):
            z[L.q(k)] = q
        F = res.forces.reshape(-1)
        for k in range(self.n):
            z[L.F(k)] = F
        for k in range(N_TAU):
            z[L.tau(k)] = res.tau
        return z

    def _shift(self, t0: float, knots: np.ndarray) -> np.ndarray:
        """Previous solution evaluated at the new knot times (linear in time, held at the ends); the
        previous solution may have another number of knots (``take_over``)."""
        L = self.lay
        zp = self.z
        n_p = len(self.knots_prev) - 1
        f0, t0_idx = (n_p + 1) * NX, (n_p + 1) * NX + n_p * NF     # the previous layout's F and tau
        tp = self.t0_prev + self.knots_prev
        tn = t0 + knots
        z = np.empty(L.n_z)
        z[:L.f0] = _interp_rows(tn, tp, zp[:f0].reshape(n_p + 1, NX)).reshape(-1)
        z[L.f0:L.t0] = _interp_rows(tn[:-1], tp[:-1], zp[f0:t0_idx].reshape(n_p, NF)).reshape(-1)
        z[L.t0:] = _interp_rows(tn[:N_TAU], tp[:N_TAU], zp[t0_idx:].reshape(N_TAU, NJ)).reshape(-1)
        return z

    def take_over(self, other: "Nmpc", iterations: int = 1) -> None:
        """Plan on from ``other``'s last plan (an NMPC of the same robot and horizon at another knot
        spacing, ``nmpc/coarse.py``): its solution becomes the warm start (shifted to this NMPC's
        knots at the next tick), its gait, command ramp and torque references are this one's from now
        on; the QP backend starts over (its duals belong to another QP's rows) and this NMPC's own
        earlier solution, if any, is dropped; the next tick makes ``iterations`` SQP iterations (the
        warm start, sampled from another grid, does not satisfy this one's dynamics, and the duals
        start at zero: in a lockstep walk_mixed switched every 0.5 s, the first plan's violation after
        a switch while walking was 1.5-18x the worst of the three before it with one iteration,
        0.2-3.5x with two: ``tests/test_coarse.py``). Before
        ``other`` has planned: as new."""
        if other.z is None:
            self.reset()
            return
        self.z = other.z.copy()
        self.knots_prev = other.knots_prev.copy()
        self.t0_prev = other.t0_prev
        self.tau0_prev = other.tau0_prev.copy()
        self.last_violation = other.last_violation
        self.gait, self.ramp = other.gait, other.ramp
        self._tau_ref, self._tau_ref_t = other._tau_ref, other._tau_ref_t
        self.backend.reset()
        self._iterations_next = iterations

    # ------------------------------------------------------------------ NLP pieces
    def _stage_inputs(self, z: np.ndarray, out: np.ndarray) -> None:
        L = self.lay
        X = z[:L.f0].reshape(self.n + 1, NX)
        W = out.reshape(self.n, N_STAGE_IN)
        W[:, :NX] = X[:-1]
        W[:, NX:2 * NX] = X[1:]
        W[:, 2 * NX:] = z[L.f0:L.t0].reshape(self.n, NF)

    def _tau_inputs(self, z: np.ndarray, out: np.ndarray) -> None:
        out[:] = z[self._tau_in_idx]

    def _evaluate(self, stage_fn, tau_fn, z: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        """Run the generated stage and torque functions at z; G(z) (their first outputs)."""
        self._stage_inputs(z, stage_fn.inputs[0])
        stage_fn.inputs[1][:] = self.params.reshape(-1)
        stage_fn()
        self._tau_inputs(z, tau_fn.inputs[0])
        tau_fn.inputs[1][:] = self.tau_dt
        tau_fn()
        L = self.lay
        cbf = self._cbf_A0 @ z[L.v(0)] + self._cbf_A1 @ z[L.v(1)] + self._cbf_c
        return np.concatenate([z[:NX] - x_hat, stage_fn.outputs[0], tau_fn.outputs[0], cbf,
                               self.form.box_values(z)])

    def _set_cbf(self, x_hat: np.ndarray, dt0: float) -> None:
        """The CBF rows (11) from the terms at x_0 = x_hat (their values never depend on the guess)."""
        if self.f_cbf is None:
            return
        f = self.f_cbf
        f.inputs[0][:] = x_hat[:NV]
        f.inputs[1][:] = x_hat[NV:]
        f()
        r, c = self._cbf_J_idx
        self._cbf_J[r, c] = f.outputs[1]
        self.cbf_h = f.outputs[0].copy()
        self._cbf_A0, self._cbf_A1, self._cbf_c = collision.cbf_row(
            self.cbf_h, self._cbf_J, f.outputs[2], dt0, self.cfg.nmpc.cbf_alpha1, self.cfg.nmpc.cbf_alpha2)
        self._cbf_nz[:], _ = self.form.cbf_values(self.cbf_h, self._cbf_J, f.outputs[2], dt0)

    def constraints(self, z: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        """G(z) (values only, for the line search)."""
        return self._evaluate(self.f_stage_g, self.f_tau_g, z, x_hat)

    def linearize(self, z: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        """G(z) and, into self.A.data, its Jacobian."""
        G = self._evaluate(self.f_stage_j, self.f_tau_j, z, x_hat)
        a = self._n_init
        self.vals[a:a + self._n_stage_nz] = self.f_stage_j.outputs[1]
        a += self._n_stage_nz
        self.vals[a:a + self._n_tau_nz] = self.f_tau_j.outputs[1]
        a += self._n_tau_nz
        self.vals[a:a + self._n_cbf_nz] = self._cbf_nz
        self.A.data[:] = self.vals[self.perm]
        return G

    def _relax_bounds(self, q: np.ndarray) -> None:
        """This tick's bounds of the rows on q_k alone (``Formulation.collision_rows``,
        ``joint_position_rows``): the formulation's, widened at every knot to include their values at
        the start state q (planner coordinates), so that a violated row may not get worse and
        tightens back as the state recovers. The stance can hold such a row violated (the feet too
        close after a walk; a hip pressed past its limit, which MuJoCo's soft limits allow), and then
        the QP is infeasible for as long as the feet stay down: ADMM's iterate on an infeasible QP
        drifts until the plans are useless (seen standing after a lateral walk). h at q: the CBF's
        (``_set_cbf``, called before) or the distance function's. ``h0`` kept."""
        if self.f_h is not None:
            self.f_h.inputs[0][:] = q
            self.f_h()
            self.h0 = self.f_h.outputs[0].copy()
        else:
            self.h0 = self.cbf_h
        form, n = self.form, self.n
        for rows, value, stat in ((form.collision_rows, self.h0, "collision_relaxed"),
                                  (form.joint_position_rows, q[6:NV], "joint_limits_relaxed")):
            v, lo, hi = np.tile(value, n), form.lower[rows], form.upper[rows]
            self.lower[rows] = np.minimum(lo, v)
            self.upper[rows] = np.maximum(hi, v)
            if np.any(v < lo) or np.any(v > hi):
                self.stats[stat] += 1

    def cost_value(self, z: np.ndarray, G: np.ndarray) -> float:
        """The NLP's cost at z (constraint values G): the least squares, plus the barrier's."""
        c = self.form.cost.value(z)
        return c if self.barrier is None else c + self.barrier.value(G)

    def violation(self, G: np.ndarray) -> float:
        lo, hi = self.lower, self.upper
        return float(np.sum(np.maximum(0.0, lo - G)) + np.sum(np.maximum(0.0, G - hi)))

    # ------------------------------------------------------------------ references
    def _set_references(self, q_meas: np.ndarray, cmd: VelocityCommand, sched, tau_ref: np.ndarray) -> None:  # noqa: C901
        c = self.form.cost
        r = c.r
        r[:] = 0.0
        knots = sched.knots_s
        yaw0 = q_meas[5]
        # the command as the ramp brings it over the horizon (nmpc/command.py), in the heading frame
        vh, wz, dyaw = self.ramp.profile(knots[1:], (cmd.vx, cmd.vy, cmd.wz))
        yaw = yaw0 + dyaw
        vx = np.cos(yaw) * vh[:, 0] - np.sin(yaw) * vh[:, 1]
        vy = np.sin(yaw) * vh[:, 0] + np.cos(yaw) * vh[:, 1]
        r[c.slices["velocity"]] = np.stack([vx, vy], axis=1).reshape(-1)
        r[c.slices["yaw_rate"]] = wz
        r[c.slices["height"]] = cmd.height
        r[c.slices["yaw"]] = yaw
        r[c.slices["posture"]] = np.tile(self.posture.joints_at(cmd.height), self.n)
        fref = np.zeros((self.n, NC, 3))
        n_st = np.maximum(sched.contact.sum(axis=1), 1.0)
        fref[:, :, 2] = sched.contact * (self.mass * GRAVITY / n_st)[:, None]
        r[c.slices["force"]] = fref.reshape(-1)
        r[c.slices["torque"]] = np.tile(tau_ref, N_TAU)
        r[c.slices["torque_change"]] = self.tau0_prev

    def _torque_reference(self, state: State) -> np.ndarray:
        """The joint torques the cost pulls tau_0, tau_1 towards: walking, the static balance of the
        nominal stance; standing, the static balance at the measured configuration.

        The nominal stance's torques in another stance (feet closer or turned after a walk) ask for
        hip torques that only opposing horizontal contact forces can balance: standing after a
        lateral walk the plans squeezed the feet with 3-5 N each way, and MuJoCo's soft friction let
        them creep towards each other (~6 mm/s) until they met. At the measured configuration the
        balance's forces carry no such internal part. Solved at most every
        ``TORQUE_REFERENCE_PERIOD_S`` of a stance (0.7 ms a solve here, with the kinematics): the
        stance changes slowly, and the reference only regularises the torques."""
        if self.gait.walking:
            self._tau_ref_t = None
            return self.static.nominal.tau
        t = state.t_ns * 1e-9
        if self._tau_ref_t is None or not 0.0 <= t - self._tau_ref_t < TORQUE_REFERENCE_PERIOD_S:
            self._tau_ref = self.static.solve(self.static.measured(state)[0]).tau
            self._tau_ref_t = t
        return self._tau_ref

    # ------------------------------------------------------------------ the tick
    def plan(self, state: State, cmd: VelocityCommand, start=None) -> Plan:
        """The plan from ``state``; with ``start`` (``predict.Start``: a predicted state in planner
        coordinates and the time it stands for) from that state instead, knot 0 at ``start.t_ns``."""
        t_start = time.perf_counter()
        clock0 = codegen.Compiled.clock_s
        L = self.lay
        nc = self.cfg.nmpc
        t0_ns = state.t_ns if start is None else int(start.t_ns)
        t0 = t0_ns * 1e-9
        if start is None:
            q_meas, v_meas = mujoco_to_planner(state.q, state.v)
        else:
            q_meas, v_meas = np.array(start.q, dtype=float), np.array(start.v, dtype=float)
        active = max(abs(cmd.vx), abs(cmd.vy), abs(cmd.wz)) > nc.gait.command_deadband
        margin, lead = None, "right"
        if nc.gait.push_step and not self.gait.walking and not active:
            _, margin, offset = self.capture(q_meas, v_meas)
            lead = self.capture.lead(q_meas[5], offset)
        self.gait.update(t0, active, float(np.hypot(cmd.vx, cmd.vy)),
                         (float(v_meas[0]), float(v_meas[1]), float(v_meas[5])), margin, lead)
        if margin is not None and self.gait.walking:
            self.stats["push_steps"] += 1
        sched = schedule(self.gait, t0, self.n, self.dt)
        if self.z is not None:                      # keep yaw continuous with the previous plan
            q_meas[5] += 2 * np.pi * np.round((self.z[L.q(0)][5] - q_meas[5]) / (2 * np.pi))
        x_hat = np.concatenate([q_meas, v_meas])
        z = self._shift(t0, sched.knots_s) if self.z is not None else self._static_guess(q_meas, state)
        z[:NX] = x_hat
        P = self.params
        P[:, 0] = sched.dt
        P[:, 1:5] = sched.contact
        P[:, 5:9] = sched.height[1:]
        th1 = sched.contact.copy()
        th1[:-1] = np.maximum(sched.contact[:-1], sched.contact[1:])
        P[:, 9:13] = th1
        P[:, 13] = self.cfg.mu
        self.tau_dt[:] = sched.dt[:N_TAU]
        self._set_cbf(x_hat, float(sched.dt[0]))
        self._relax_bounds(q_meas)
        self.ramp.update(t0, (cmd.vx, cmd.vy, cmd.wz))
        self._set_references(q_meas, cmd, sched, self._torque_reference(state))
        t_pre = (time.perf_counter() - t_start) * 1e3
        first = self.z is None
        t_data = t_qp = t_ls = t_native = 0.0
        iterations = self.cfg.nmpc.init_iterations if first else max(1, self._iterations_next)
        self._iterations_next = 1
        for _ in range(iterations):
            z, G_new, c_new, alpha, v_new, qp, td, tq, tl = self._sqp_step(z, x_hat)
            t_data += td
            t_qp += tq
            t_ls += tl
            t_native += qp.native_ms
        z_new = z
        if not np.all(np.isfinite(z_new)):
            self.stats["resets"] += 1
            self.backend.reset()
            z_new = self._static_guess(q_meas, state)
            z_new[:NX] = x_hat
            v_new = float("nan")
            G_new = self.constraints(z_new, x_hat)
            c_new = self.cost_value(z_new, G_new)
        self.z = z_new
        self.knots_prev = sched.knots_s.copy()
        self.t0_prev = t0
        self.tau0_prev = z_new[L.tau(0)].copy()
        self.last_violation = v_new
        X = z_new[:L.f0].reshape(self.n + 1, NX)
        F = z_new[L.f0:L.t0].reshape(self.n, NC, 3)
        tau = z_new[L.t0:].reshape(N_TAU, NJ)
        total = (time.perf_counter() - t_start) * 1e3
        t_deriv = (codegen.Compiled.clock_s - clock0) * 1e3
        margins = self._margins(G_new, X, F, tau, sched)
        return Plan(seq=0, t_ns=state.t_ns, t_start_ns=t0_ns, mode="nmpc", backend=self.backend.name,
                    knots_s=sched.knots_s.copy(), q=X[:, :NV].copy(), v=X[:, NV:].copy(), tau=tau.copy(),
                    forces=F.copy(), contact=sched.contact.copy(),
                    timing_ms={"qp_data": t_pre + t_data, "qp_step": t_qp,
                               "qp_update": qp.update_ms, "qp_admm": qp.solve_ms,
                               "line_search": t_ls, "total": total,
                               # in compiled code: the generated derivatives, the QP solver's calls
                               "derivatives": t_deriv, "qp_native": t_native},
                    residuals={"primal": qp.primal_res, "dual": qp.dual_res, "alpha": alpha,
                               "violation": v_new if np.isfinite(v_new) else -1.0,
                               "cost": c_new},
                    margins=margins)

    def _sqp_step(self, z: np.ndarray, x_hat: np.ndarray):
        """One SQP iteration from z: linearise, QP, filter line search.

        Returns (z_new, G(z_new), cost(z_new), alpha, violation, QpResult, QP-data ms, QP-step ms,
        line-search ms)."""
        t0 = time.perf_counter()
        G = self.linearize(z, x_hat)
        cost = self.form.cost
        grad = cost.gradient(z)
        hess = None
        if self.barrier is not None:               # the penalty's Gauss-Newton model at z
            g_b, hess = self.barrier.model(G, self.vals)
            grad[self.barrier.q_cols] += g_b
        l = self.lower - G
        u = self.upper - G
        t1 = time.perf_counter()
        d, qp = self.backend.solve(self.A.data, grad, l, u, self.params[:, 0], hess=hess)
        t2 = time.perf_counter()
        ls = self.cfg.nmpc.line_search
        c0, v0 = self.cost_value(z, G), self.violation(G)
        alpha, z_new, G_new, c_new, v_new = 0.0, z, G, c0, v0
        if np.all(np.isfinite(d)):
            for a in ls.alphas:
                zt = z + a * d
                Gt = self.constraints(zt, x_hat)
                vt = self.violation(Gt)
                ct = self.cost_value(zt, Gt)
                less_violation = vt <= (1 - ls.gamma_violation) * v0
                less_cost = ct <= c0 - ls.gamma_cost * v0 and vt <= ls.max_violation
                if less_violation or less_cost:
                    alpha, z_new, G_new, c_new, v_new = a, zt, Gt, ct, vt
                    break
            else:
                # no step accepted: the QP's solution was of no use, and its dual would warm-start
                # the next QP from there. Seen with --collision full --cbf in walk_push: from
                # 5.07 s every step rejected, the primal residual growing from 1.8 to 30 in 0.2 s,
                # the robot down at 5.5 s; with the next QP started cold it stayed up
                self.stats["line_search_rejected"] += 1
                self.backend.reset()
        t3 = time.perf_counter()
        return z_new, G_new, c_new, alpha, v_new, qp, (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3

    def _margins(self, G, X, F, tau, sched) -> dict[str, float]:
        """Constraint margins of the plan (X, F, tau) whose constraint values are G."""
        mu_eff = self.cfg.mu / np.sqrt(2.0)
        st = sched.contact > 0.5
        fz, fx, fy = F[:, :, 2], F[:, :, 0], F[:, :, 1]
        fr = mu_eff * fz - np.maximum(np.abs(fx), np.abs(fy))
        qj = X[1:, 6:NV]
        vj = X[1:, NV + 6:]
        L = self.lay
        a, b = L.block("collision")
        coll_rows = G[NX:NX + self.n * L.stage_rows].reshape(self.n, L.stage_rows)[:, a:b]
        simple = self.form.collision == "simple"
        if simple:
            coll_rows = coll_rows + self.cfg.nmpc.foot_distance_min
        out = {"friction": float(fr[st].min()) if st.any() else 0.0,
               "joint_position": float(np.minimum(qj - POSITION_LOWER, POSITION_UPPER - qj).min()),
               "joint_velocity": float((VELOCITY_LIMIT - np.abs(vj)).min()),
               "torque": float((TORQUE_LIMIT - np.abs(tau)).min()),
               "collision": float(coll_rows.min())}
        if not simple:                  # the smallest predicted distance per pair group, knots 1..N
            for g in self._groups:
                out[f"collision_{g}"] = float(coll_rows[:, self._group_cols[g]].min())
        if L.n_cbf:                     # the CBF rows (11) at the plan: >= 0 when satisfied [m/s^2]
            out["cbf"] = float(G[L.r_cbf:L.r_box].min())
        return out
