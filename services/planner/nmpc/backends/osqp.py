"""OSQP on the paper's form of QP (13): fixed sparsity, only values change between ticks."""
from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from services.planner.nmpc.backends.backend import QpBackend, QpResult
from shared.errors import FormulationError


class OsqpBackend(QpBackend):
    """QP (13) with fixed sparsity; only values change between ticks.

    The QP is handed over unscaled (P (n, n), A (m, n) CSC, q (n,), l, u (m,)) and solved in the
    scaled variables d = D d_tilde with rows E A D (``col_scale`` D (n,), ``row_scale`` E (m,)): OSQP
    sees P_tilde = D P D, q_tilde = D q, A_tilde = E A D, E l <= . <= E u. ``solve`` returns the
    unscaled step d. The dual y_tilde of the scaled rows is kept for the next warm start. On top
    of D and E, OSQP (1.x) recomputes its own Ruiz equilibration (``scaling`` iterations) from the
    current values at every update.
    """

    name = "osqp"

    def __init__(self, P: sp.csc_matrix, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray,
                 iters: int, rho: float, sigma: float, alpha: float, col_scale: np.ndarray,
                 row_scale: np.ndarray, scaling: int, hess_cols: np.ndarray | None = None):
        super().__init__()
        self.D = np.asarray(col_scale, dtype=float)
        self.E = np.asarray(row_scale, dtype=float)
        A = A.tocsc()
        A.sort_indices()
        cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
        self._nz_scale = self.E[A.indices] * self.D[cols]       #: per nonzero of A (CSC order)
        self._Ax = np.empty(A.nnz)
        Ds = sp.diags(self.D)
        Pt = sp.triu((Ds @ P @ Ds).tocsc(), format="csc")
        self._hess = None
        if hess_cols is not None:
            Pt = self._with_blocks(Pt, np.asarray(hess_cols, dtype=np.int64))
        At = A.copy()
        At.data = A.data * self._nz_scale
        self.prob = osqp.OSQP()
        self.prob.setup(P=Pt, q=np.zeros(P.shape[0]), A=At, l=self.E * l,
                        u=self.E * u, max_iter=iters, check_termination=0, warm_starting=True,
                        polishing=False, adaptive_rho=False, rho=rho, sigma=sigma, alpha=alpha,
                        scaling=scaling, verbose=False, eps_abs=1e-6, eps_rel=1e-6,
                        # never stop on an (inaccurate) infeasibility certificate: OSQP checks it
                        # at the last iteration and would return the certificate instead of the
                        # iterate, and the certificate (|y| ~ 1e9) would poison the dual warm start
                        eps_prim_inf=1e-30, eps_dual_inf=1e-30)
        self.n, self.m = A.shape[1], A.shape[0]
        self.y = np.zeros(self.m)

    def _with_blocks(self, Pt: sp.csc_matrix, hess_cols: np.ndarray) -> sp.csc_matrix:
        """P's upper triangle with the structure of the Hessian blocks on ``hess_cols`` (N, c)
        added (values 0), and the maps that ``solve`` adds each QP's blocks with."""
        n_blk, c = hess_cols.shape
        a, b = np.triu_indices(c)                       # hess_cols rows are increasing: a <= b is upper
        if np.any(np.diff(hess_cols, axis=1) <= 0):
            raise FormulationError("hess_cols: each row must be strictly increasing")
        br, bc = hess_cols[:, a].reshape(-1), hess_cols[:, b].reshape(-1)
        Pc = Pt.tocoo()
        rows, cols = np.concatenate([Pc.row, br]), np.concatenate([Pc.col, bc])
        pat = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=Pt.shape).tocsc()
        pat.sum_duplicates()
        pat.sort_indices()
        pat.data = np.arange(1, pat.nnz + 1, dtype=float)          # position + 1 of every entry

        def position(r, cc):
            return np.asarray(pat[r, cc]).reshape(-1).astype(np.int64) - 1

        self._Px0 = np.zeros(pat.nnz)
        self._Px0[position(Pc.row, Pc.col)] = Pc.data
        self._hess = (position(br, bc), a, b, self.D[br] * self.D[bc])
        self._Px = np.empty(pat.nnz)
        out = pat.copy()
        out.data = self._Px0.copy()
        return out

    def solve(self, Ax: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray,
              dt: np.ndarray | None = None, hess: np.ndarray | None = None) -> tuple[np.ndarray, QpResult]:
        """The step d of QP (13) (``dt``, the knot spacings, is not needed in this form); ``hess``:
        the blocks added to P on the ``hess_cols`` given at construction (``backend``)."""
        self._observe(Ax, q, l, u, dt, hess)
        t0 = time.perf_counter()
        np.multiply(Ax, self._nz_scale, out=self._Ax)
        extra = {}
        if self._hess is not None:
            pos, a, b, scale = self._hess
            self._Px[:] = self._Px0
            if hess is not None:
                self._Px[pos] += hess[:, a, b].reshape(-1) * scale
            extra["Px"] = self._Px
        elif hess is not None:
            raise FormulationError("hess given to a backend built without hess_cols")
        q_s, l_s, u_s = self.D * q, self.E * l, self.E * u
        tu = time.perf_counter()
        self.prob.update(Ax=self._Ax, q=q_s, l=l_s, u=u_s, **extra)
        t1 = time.perf_counter()
        self.prob.warm_start(x=np.zeros(self.n), y=self.y)
        ts = time.perf_counter()
        res = self.prob.solve(raise_error=False)
        t2 = time.perf_counter()
        x = self.D * np.asarray(res.x, dtype=float)
        if "infeasible" in str(res.info.status) or not np.all(np.isfinite(x)):
            x[:] = np.nan                  # no usable step; keep the previous dual warm start
        elif np.all(np.isfinite(res.y)):
            self.y = np.array(res.y, dtype=float)
        info = res.info
        return x, QpResult(str(info.status), int(info.iter), float(info.prim_res), float(info.dual_res),
                           (t1 - t0) * 1e3, (t2 - t1) * 1e3, ((t1 - tu) + (t2 - ts)) * 1e3)

    def reset(self) -> None:
        self.y = np.zeros(self.m)
