"""What a QP backend of the NMPC is: ``solve(Ax, q, l, u, dt, hess=None) -> (step, QpResult)``,
``reset()``, a ``name`` and a list of ``observers``.

``hess``: Hessian blocks added to the constant cost P for this QP only, (N, c, c) on the columns
``hess_cols`` (N, c) that the backend was built with (the relaxed-barrier penalty's Gauss-Newton
term on q_k+1, ``nmpc/barrier.py``); None: P alone.

An observer is a callable that the backend calls with every QP it is handed (``QpData``), before
solving it, e.g. to record the planner's QPs (``wbmpc/recorded_qps.py``). It gets the backend's own
arrays (no copy is made for it): an observer that keeps them copies them (``QpData.copy``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class QpResult:
    """Outcome of the QP step."""

    status: str
    iterations: int
    primal_res: float
    dual_res: float
    update_ms: float       #: OSQP update (refactorisation)
    solve_ms: float        #: ADMM iterations
    native_ms: float = 0.0  #: of update_ms + solve_ms, the time inside the solver's compiled calls


@dataclass(frozen=True)
class QpData:
    """One QP (13) as handed to a backend: A's values in the CSC order of ``Nmpc.A`` (nnz,), the
    gradient q (n,), the bounds l, u (m,), the knot spacings dt (N,) [s] and the Hessian blocks
    added to P (``hess``, or None)."""

    Ax: np.ndarray
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    dt: np.ndarray
    hess: np.ndarray | None = None

    def copy(self) -> QpData:
        return QpData(self.Ax.copy(), self.q.copy(), self.l.copy(), self.u.copy(),
                      np.array(self.dt, dtype=float), None if self.hess is None else self.hess.copy())


QpObserver = Callable[[QpData], None]


class QpBackend:
    """Base of the backends: the ``observers`` and their call (``_observe``)."""

    name = ""

    def __init__(self) -> None:
        self.observers: list[QpObserver] = []

    def _observe(self, Ax: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray, dt, hess=None) -> None:
        if self.observers:
            qp = QpData(Ax, q, l, u, dt, hess)
            for fn in self.observers:
                fn(qp)
