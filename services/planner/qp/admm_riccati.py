"""ADMM with OSQP's splitting, the x-update by a Riccati recursion (NumPy reference).

Problem: a ``StagewiseQP``; the dynamics are kept as hard equalities inside the x-update, the stage
rows s_k = S_k w_k (S_k = [C_k D_k]) are split off as in OSQP (z = S w, z in [l, u]).

Iteration (OSQP's, with the x-update restricted to the dynamics' affine set):

    w~   = argmin 1/2 w^T (H + sigma I + S^T R S) w + (h - sigma w^j + S^T (y^j - R z^j))^T w
           s.t. x_0 = x0, x_k+1 = A_k x_k + B_k u_k + c_k           (Riccati)
    z~   = S w~
    w^j+1 = alpha w~ + (1 - alpha) w^j
    z^j+1 = Pi_[l,u](alpha z~ + (1 - alpha) z^j + R^-1 y^j)
    y^j+1 = y^j + R (alpha z~ + (1 - alpha) z^j - z^j+1)

R = diag(rho_i): rho for inequality rows, 1e3 rho for equality rows (u - l < 1e-4) and 1e-6 for
rows free on both sides, as OSQP. w~ and w^j satisfy the dynamics exactly, so does every affine
combination: the dynamics hold to machine precision at every iterate (the warm start is made
dynamically feasible by rolling its inputs out from x0).

Riccati (``factor``, once per QP: depends on H, A, B, S, rho and sigma only), with
Q_k = H_k + sigma I + S_k^T R_k S_k split in (x, u) blocks:

    P_N = Q_N,xx
    Quu = Q_uu + B^T P' B,  Qux = Q_ux + B^T P' A,  Qxx = Q_xx + A^T P' A      (P' = P_k+1)
    L L^T = Quu,  K_k = -Quu^-1 Qux,  P_k = Qxx + Qux^T K_k

and per ADMM iteration (``solve_x``) a backward pass on vectors with the stage gradient g_k:

    s = p_k+1 + P_k+1 c_k,  q_u = g_u + B^T s,  q_x = g_x + A^T s
    k_k = -Quu^-1 q_u,  p_k = q_x + K_k^T q_u          (p_N = g_N)

and a forward pass u_k = K_k x_k + k_k, x_k+1 = A_k x_k + B_k u_k + c_k.

Compiled backends (``wbmpc_native``, built from ``native/``; same iteration and residuals):

- ``PatternRiccatiAdmm``: the sparsity patterns of A_k, B_k, S_k = [C_k D_k] (S_N = C_N) and H_k
  (both triangles) are given once as (rows, cols, ptr): local indices per stage, stages
  concatenated, ptr the stage offsets. ``factor`` takes the values in pattern order and the bounds,
  ``solve`` the vectors of one QP; neither does any pattern work. The C++ code keeps A, B, H
  column-major and S row-major sparse (and, for the iterations, by kind of row: a dense block of
  the long rows, triples of the one-nonzero rows, padded segments), P, K and the Cholesky factors dense, and uses
  Y = L^-1 Qux in place of K (K = -L^-T Y, P = Qxx - Y^T Y); the factorisation uses the symmetric
  part of H. The GIL is released in ``factor`` and ``solve``. With ``single`` the iterations'
  products with L^-1 and Y are in float (see the class).
- ``CompiledRiccatiAdmm``: the reference's API on a ``StagewiseQP``; derives the patterns from the
  nonzeros of the dense blocks (``qp_patterns``; H: nonzeros of H or H^T) and builds a new
  ``PatternRiccatiAdmm`` when the sizes or a pattern change.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from services.planner.qp.stagewise import INF, StagewiseQP
from shared.errors import FormulationError, WbmpcError

RHO_MIN = 1e-6
RHO_EQ_OVER_RHO_INEQ = 1e3
RHO_TOL = 1e-4


def rho_vector(lo: np.ndarray, up: np.ndarray, rho: float) -> np.ndarray:
    """OSQP's per-row rho: free rows RHO_MIN, equality rows 1e3 rho, others rho."""
    r = np.full(len(lo), float(rho))
    free = (lo <= -INF) & (up >= INF)
    eq = ~free & (up - lo < RHO_TOL)
    r[free] = RHO_MIN
    r[eq] = RHO_EQ_OVER_RHO_INEQ * rho
    return r


@dataclass
class AdmmResult:
    w: np.ndarray
    y: np.ndarray
    z: np.ndarray
    iterations: int
    primal_res: float          #: ||S w - z||_inf
    dual_res: float            #: ||reduced gradient of the Lagrangian||_inf (costates eliminated)
    dynamics_res: float        #: max |x_k+1 - A x_k - B u_k - c_k|, |x_0 - x0|
    history: dict[str, np.ndarray] = field(default_factory=dict)  #: per iteration (``record``)


class NumpyRiccatiAdmm:
    """Reference implementation; ``factor(qp)`` then ``solve(qp, iters, w0, y0)``."""

    def __init__(self, rho: float = 0.1, sigma: float = 1e-6, alpha: float = 1.6):
        self.rho, self.sigma, self.alpha = float(rho), float(sigma), float(alpha)
        self._qp: StagewiseQP | None = None

    # ------------------------------------------------------------------ factorisation
    def factor(self, qp: StagewiseQP) -> None:
        N, nx = qp.N, qp.nx
        lo, up = qp.bounds()
        self.rho_vec = rho_vector(lo, up, self.rho)
        self.lo, self.up = lo, up
        self.rows = qp.row_slices()
        self.S = [qp.stage_matrix(k) for k in range(N + 1)]
        self.R = [self.rho_vec[self.rows[k]] for k in range(N + 1)]
        Q = [qp.H[k] + self.sigma * np.eye(qp.H[k].shape[0]) + self.S[k].T @ (self.R[k][:, None] * self.S[k])
             for k in range(N + 1)]
        self.P = [None] * (N + 1)
        self.K = [None] * N
        self.Lc = [None] * N
        P = 0.5 * (Q[N] + Q[N].T)
        self.P[N] = P
        for k in range(N - 1, -1, -1):
            A, B = qp.A[k], qp.B[k]
            Qk = Q[k]
            PA, PB = P @ A, P @ B
            Quu = Qk[nx:, nx:] + B.T @ PB
            Qux = Qk[nx:, :nx] + B.T @ PA
            Qxx = Qk[:nx, :nx] + A.T @ PA
            Lc = sla.cho_factor(Quu, lower=True) if Quu.size else None
            K = -sla.cho_solve(Lc, Qux) if Quu.size else np.zeros((0, nx))
            P = Qxx + Qux.T @ K
            P = 0.5 * (P + P.T)
            self.P[k], self.K[k], self.Lc[k] = P, K, Lc
        self._qp = qp

    def solve_x(self, qp: StagewiseQP, g: list[np.ndarray]) -> np.ndarray:
        """argmin 1/2 w^T Q w + g^T w subject to the dynamics (after ``factor``)."""
        N, nx = qp.N, qp.nx
        p = g[N]
        kff = [None] * N
        for k in range(N - 1, -1, -1):
            s = p + self.P[k + 1] @ qp.c[k]
            qu = g[k][nx:] + qp.B[k].T @ s
            kff[k] = -sla.cho_solve(self.Lc[k], qu) if qu.size else qu
            if k > 0:
                p = g[k][:nx] + qp.A[k].T @ s + self.K[k].T @ qu
        w = np.empty(qp.n_w)
        x = qp.x0
        for k in range(N):
            u = self.K[k] @ x + kff[k]
            w[qp.xs(k)] = x
            w[qp.us(k)] = u
            x = qp.A[k] @ x + qp.B[k] @ u + qp.c[k]
        w[qp.xs(N)] = x
        return w

    # ------------------------------------------------------------------ ADMM
    def _stage_values(self, qp: StagewiseQP, w: np.ndarray) -> np.ndarray:
        return np.concatenate([self.S[k] @ w[qp.ws(k)] for k in range(qp.N + 1)])

    def solve(self, qp: StagewiseQP, iters: int, w0: np.ndarray | None = None, y0: np.ndarray | None = None,
              record: bool = False) -> AdmmResult:
        """``iters`` ADMM iterations (no termination test) from the warm start (w0, y0).

        ``qp`` may differ from the factorised one in x0, c, h and the bounds' finite values (with
        the same equality / free row pattern): those enter the vector passes only.
        """
        if self._qp is None:
            self.factor(qp)
        N = qp.N
        sig, al = self.sigma, self.alpha
        lo, up = qp.bounds()
        Rv = self.rho_vec
        if w0 is None:
            w = qp.rollout([np.zeros(n) for n in qp.nu])
        else:                                  # make the warm start dynamically feasible
            w = qp.rollout([w0[qp.us(k)] for k in range(N)])
        y = np.zeros(qp.n_rows) if y0 is None else np.array(y0, dtype=float)
        z = self._stage_values(qp, w)
        hist = {"primal_res": [], "dual_res": [], "dynamics_res": []} if record else {}
        for _ in range(iters):
            t = y - Rv * z
            g = [qp.h[k] - sig * w[qp.ws(k)] + self.S[k].T @ t[self.rows[k]] for k in range(N + 1)]
            wt = self.solve_x(qp, g)
            zt = self._stage_values(qp, wt)
            w = al * wt + (1.0 - al) * w
            zr = al * zt + (1.0 - al) * z
            zn = np.clip(zr + y / Rv, lo, up)
            y = y + Rv * (zr - zn)
            z = zn
            if record:
                hist["primal_res"].append(np.abs(self._stage_values(qp, w) - z).max(initial=0.0))
                hist["dual_res"].append(np.abs(qp.reduced_gradient(w, y)).max(initial=0.0))
                hist["dynamics_res"].append(qp.dynamics_residual(w))
        return AdmmResult(w, y, z, iters, float(np.abs(self._stage_values(qp, w) - z).max(initial=0.0)),
                          float(np.abs(qp.reduced_gradient(w, y)).max(initial=0.0)), qp.dynamics_residual(w),
                          {k: np.array(v) for k, v in hist.items()})


def native_module():
    """The compiled module ``wbmpc_native``, or a clear error naming how it is built."""
    try:
        import wbmpc_native
    except ImportError as e:
        raise WbmpcError("the compiled Riccati-ADMM (module wbmpc_native) is not installed: it is built from "
                         "native/ by the set-up step (make; or: pip install ./native)") from e
    return wbmpc_native


Pattern = tuple  #: (rows, cols, ptr): local indices per stage, stages concatenated, ptr = stage offsets


def _family_pattern(blocks: list[np.ndarray], symmetric: bool = False) -> tuple[Pattern, np.ndarray]:
    """Pattern (rows, cols, ptr) and values of one matrix family (one dense block per stage): the
    nonzeros of each block (for ``symmetric``: of M or M^T), row-major."""
    rows, cols, vals, ptr = [], [], [], [0]
    for M in blocks:
        M = np.asarray(M, dtype=float)
        nz = M != 0
        if symmetric:
            nz = nz | nz.T
        r, c = np.nonzero(nz)
        rows.append(r)
        cols.append(c)
        vals.append(M[r, c])
        ptr.append(ptr[-1] + len(r))
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    return (cat(rows).astype(np.int64), cat(cols).astype(np.int64), np.array(ptr, dtype=np.int64)), cat(vals)


def qp_patterns(qp: StagewiseQP) -> tuple[tuple[Pattern, Pattern, Pattern, Pattern],
                                          tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """The nonzero patterns of A_k, B_k, S_k = [C_k D_k] and H_k (nonzeros of H_k or H_k^T) of a
    ``StagewiseQP`` and the values in pattern order: ((A, B, S, H patterns), (A, B, S, H values))."""
    fams = [_family_pattern(qp.A), _family_pattern(qp.B),
            _family_pattern([qp.stage_matrix(k) for k in range(qp.N + 1)]), _family_pattern(qp.H, symmetric=True)]
    return tuple(p for p, _ in fams), tuple(v for _, v in fams)


class PatternRiccatiAdmm:
    """The compiled algorithm on a fixed sparsity pattern, values per call (no per-call pattern work).

    ``A_pat``, ``B_pat``, ``S_pat``, ``H_pat``: (rows, cols, ptr) each, integer arrays; rows / cols are
    local to the stage's block, the stages are concatenated and ``ptr`` holds the stage offsets (len
    N + 1 for A, B; N + 2 for S = [C D], S_N = C_N, and for H, whose pattern lists both triangles).
    ``factor`` takes the values in pattern order (float64 arrays are passed without copies) and the
    bounds (for the per-row rho); ``solve`` the vectors of one QP (c: (N nx,), h: (n_w,)). Bounds at or
    beyond +-INF count as infinite. One object is not meant for concurrent calls (they are serialised).

    ``single``: the iterations' products with the factorisation (L_k^-1 and Y_k, the largest operands
    of an iteration) in float, from float copies that ``factor`` makes; everything else in double,
    the dynamics' sums included, so that they still hold to double precision at every iterate. The
    x-update is then exact to float precision (~1e-7 relative): on a warm-started sequence of the
    planner's QPs the residuals after 20 iterations are within 1 % of double's, after 200 within 2 %; the
    iterations take ~0.83x the time. The price is a floor: long solves stall near a dual residual of
    1e-3 (``tests/test_riccati.py``), where double goes on to 1e-12.
    """

    def __init__(self, N: int, nx: int, nu, m, A_pat: Pattern, B_pat: Pattern, S_pat: Pattern,
                 H_pat: Pattern, rho: float = 0.1, sigma: float = 1e-6, alpha: float = 1.6,
                 single: bool = False):
        wbmpc_native = native_module()
        self.rho, self.sigma, self.alpha = float(rho), float(sigma), float(alpha)
        pats = []
        for name, pat in (("A", A_pat), ("B", B_pat), ("S", S_pat), ("H", H_pat)):
            if len(pat) != 3:
                raise FormulationError(f"{name}_pat must be (rows, cols, ptr), got {len(pat)} arrays")
            pats.extend(np.asarray(a, dtype=np.int64) for a in pat)
        self._impl = wbmpc_native.RiccatiAdmm(int(N), int(nx), [int(x) for x in nu], [int(x) for x in m], *pats,
                                              single=bool(single))
        self.single = bool(single)
        self.N, self.nx = int(N), int(nx)
        self.n_w, self.n_rows = self._impl.n_w, self._impl.n_rows
        self.nnz = {"A": self._impl.nnz_A, "B": self._impl.nnz_B, "S": self._impl.nnz_S, "H": self._impl.nnz_H}
        self._w0 = np.zeros(self.n_w)
        self._y0 = np.zeros(self.n_rows)

    def factor(self, A_vals: np.ndarray, B_vals: np.ndarray, S_vals: np.ndarray, H_vals: np.ndarray,
               lo: np.ndarray, up: np.ndarray) -> None:
        self.rho_vec = rho_vector(lo, up, self.rho)
        self._impl.factor(A_vals, B_vals, S_vals, H_vals, self.rho_vec, self.sigma)

    def solve(self, x0: np.ndarray, c: np.ndarray, h: np.ndarray, lo: np.ndarray, up: np.ndarray,
              w0: np.ndarray | None, y0: np.ndarray | None, iters: int, record: bool = False) -> AdmmResult:
        """``iters`` iterations from (w0, y0) (None: zeros); the inputs of w0 are rolled out from x0."""
        w, y, z, hist, pr, dr, dy = self._impl.solve(x0, c, h, lo, up, self._w0 if w0 is None else w0,
                                                     self._y0 if y0 is None else y0, int(iters), self.alpha,
                                                     record)
        history = ({"primal_res": hist[:, 0], "dual_res": hist[:, 1], "dynamics_res": hist[:, 2]}
                   if record else {})
        return AdmmResult(w, y, z, int(iters), pr, dr, dy, history)


class CompiledRiccatiAdmm:
    """The same algorithm in C++ (``wbmpc_native``); same API as the reference.

    ``factor(qp)`` takes the nonzero patterns of the QP's dense blocks (as ``qp_patterns``) and builds a
    new ``PatternRiccatiAdmm`` when the sizes or a pattern differ from the previous call's.
    """

    def __init__(self, rho: float = 0.1, sigma: float = 1e-6, alpha: float = 1.6, single: bool = False):
        self.rho, self.sigma, self.alpha = float(rho), float(sigma), float(alpha)
        self.single = bool(single)
        self._impl: PatternRiccatiAdmm | None = None
        self._key = None                          # sizes and patterns of ``_impl``

    def factor(self, qp: StagewiseQP) -> None:
        pats, vals = qp_patterns(qp)
        key = (qp.N, qp.nx, tuple(qp.nu), tuple(qp.m))
        same = (self._impl is not None and key == self._key[0]
                and all(np.array_equal(a, b) for p, q in zip(pats, self._key[1]) for a, b in zip(p, q)))
        if not same:
            self._impl = None                     # (a failed construction leaves none behind)
            self._impl = PatternRiccatiAdmm(qp.N, qp.nx, qp.nu, qp.m, *pats, rho=self.rho, sigma=self.sigma,
                                            alpha=self.alpha, single=self.single)
            self._key = (key, pats)
        lo, up = qp.bounds()
        self._impl.factor(*vals, lo, up)
        self.rho_vec = self._impl.rho_vec

    def solve(self, qp: StagewiseQP, iters: int, w0: np.ndarray | None = None, y0: np.ndarray | None = None,
              record: bool = False) -> AdmmResult:
        if self._impl is None:
            self.factor(qp)
        lo, up = qp.bounds()
        w0 = None if w0 is None else np.asarray(w0, dtype=float)
        y0 = None if y0 is None else np.asarray(y0, dtype=float)
        c = np.concatenate(qp.c) if qp.N else np.zeros(0)
        return self._impl.solve(qp.x0, c, np.concatenate(qp.h), lo, up, w0, y0, iters, record)
