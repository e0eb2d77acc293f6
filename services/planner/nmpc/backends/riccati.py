"""Riccati-ADMM on the stagewise form of QP (13) (``nmpc.stagewise_map``, ``planner.qp.admm_riccati``)."""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from services.planner.nmpc.backends.backend import QpBackend, QpResult
from services.planner.nmpc.formulation import Layout
from services.planner.nmpc.stagewise_map import NmpcStagewise
from services.planner.qp.admm_riccati import NumpyRiccatiAdmm, PatternRiccatiAdmm
from services.planner.qp.equilibrate import StagewiseScaling
from shared.errors import FormulationError, WbmpcError


class RiccatiBackend(QpBackend):
    """The same QP (13) as a stagewise QP (``nmpc.stagewise_map``), solved by ADMM with OSQP's
    splitting and a Riccati x-update (``qp.admm_riccati``): the dynamics (integration and
    v_k+1 = v_k + dt_k a_k) hold exactly at every iterate, the other rows are split as OSQP does.

    Same variables scaling D, E as the OSQP path (plus the accelerations' unit), and no Ruiz
    equilibration unless ``scaling`` (below); factorisation once per QP, then ``iters`` iterations warm-started in the dual
    (the primal from the zero step, rolled out). ``impl``: "compiled" (C++) or "numpy" (the
    reference, for tests). ``update_ms`` is the stagewise assembly plus the factorisation.
    ``hess_cols``: see ``backend`` (the H_k then carry those blocks' pattern). ``scaling`` > 0 (compiled
    only): each stagewise QP is equilibrated first by that many Ruiz passes that keep its structure
    (``qp.equilibrate``); the step and the dual warm start are mapped back and forth, and the
    residuals in the QpResult are then those of the scaled QP. The QPs are a sequence for the scaling
    (``StagewiseScaling.scaled``: D, E, c from every 10th QP), started again by :meth:`reset`.
    ``single`` (compiled only): the x-update's products with the factorisation in float
    (``PatternRiccatiAdmm``); the NumPy reference is double.
    """

    name = "riccati"

    def __init__(self, lay: Layout, P: sp.csc_matrix, A: sp.csc_matrix, box_columns: np.ndarray, dt_nominal: float,
                 iters: int, rho: float, sigma: float, alpha: float, col_scale: np.ndarray,
                 row_scale: np.ndarray, impl: str = "compiled", hess_cols: np.ndarray | None = None,
                 scaling: int = 0, single: bool = False):
        super().__init__()
        if single and impl != "compiled":
            raise WbmpcError("the Riccati backend's single precision needs impl 'compiled'")
        P = sp.csc_matrix(P)
        if (P - sp.diags(P.diagonal())).count_nonzero():
            raise FormulationError("the Riccati backend needs the NMPC's diagonal Gauss-Newton Hessian "
                                   "(least-squares cost terms on single variables)")
        self.conv = NmpcStagewise(lay, A, P.diagonal(), col_scale, row_scale, box_columns, dt_nominal, hess_cols)
        c = self.conv
        self.iters, self.impl = int(iters), impl
        if impl == "compiled":
            self.admm = PatternRiccatiAdmm(c.N, c.nx, c.nu, c.m, c.A_pat, c.B_pat, c.S_pat, c.H_pat,
                                           rho=rho, sigma=sigma, alpha=alpha, single=single)
        elif impl == "numpy":
            self.admm = NumpyRiccatiAdmm(rho=rho, sigma=sigma, alpha=alpha)
        else:
            raise WbmpcError(f"Riccati backend impl {impl!r}: valid impls compiled, numpy")
        self.scaling = None
        if scaling:
            if impl != "compiled":
                raise WbmpcError("the Riccati backend's equilibration (scaling > 0) needs impl 'compiled'")
            self.scaling = StagewiseScaling(c, iters=scaling)
        self.y = np.zeros(c.n_rows)
        self.w0 = np.zeros(c.n_w)

    def solve(self, Ax: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray,
              dt: np.ndarray, hess: np.ndarray | None = None) -> tuple[np.ndarray, QpResult]:
        self._observe(Ax, q, l, u, dt, hess)
        t0 = time.perf_counter()
        v = self.conv.values(Ax, q, l, u, dt, hess=hess)
        tf = time.perf_counter()
        sc = self.scaling
        if sc is not None:
            v = sc.scaled(v)
        if self.impl == "compiled":
            self.admm.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
            t1 = time.perf_counter()
            res = self.admm.solve(v.x0, v.c, v.h, v.lo, v.up, self.w0, self.y if sc is None else sc.y_in(self.y),
                                  self.iters)
            if sc is not None:
                res = sc.result_out(res)
        else:
            qp = self.conv.to_qp(v)
            self.admm.factor(qp)
            t1 = time.perf_counter()
            res = self.admm.solve(qp, self.iters, self.w0, self.y)
        t2 = time.perf_counter()
        native = (t2 - tf) * 1e3 if self.impl == "compiled" else 0.0   # factor and iterations (C++)
        d = self.conv.to_z(res.w)
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(res.y))):
            d[:] = np.nan                   # no usable step; keep the previous dual warm start
        else:
            self.y = res.y.copy()
        return d, QpResult("fixed_iterations", res.iterations, res.primal_res, res.dual_res,
                           (t1 - t0) * 1e3, (t2 - t1) * 1e3, native)

    def reset(self) -> None:
        self.y = np.zeros(self.conv.n_rows)
        self.w0[:] = 0.0
        if self.scaling is not None:
            self.scaling.reset()
