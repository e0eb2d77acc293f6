"""What a QP backend of the NMPC is: ``solve(Ax, q, l, u, dt) -> (step, QpResult)``, ``reset()``,
a ``name`` and a list of ``observers``.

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


@dataclass(frozen=True)
class QpData:
    """One QP (13) as handed to a backend: A's values in the CSC order of ``Nmpc.A`` (nnz,), the
    gradient q (n,), the bounds l, u (m,) and the knot spacings dt (N,) [s]."""

    Ax: np.ndarray
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    dt: np.ndarray

    def copy(self) -> QpData:
        return QpData(self.Ax.copy(), self.q.copy(), self.l.copy(), self.u.copy(),
                      np.array(self.dt, dtype=float))


QpObserver = Callable[[QpData], None]


class QpBackend:
    """Base of the backends: the ``observers`` and their call (``_observe``)."""

    name = ""

    def __init__(self) -> None:
        self.observers: list[QpObserver] = []

    def _observe(self, Ax: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray, dt) -> None:
        if self.observers:
            qp = QpData(Ax, q, l, u, dt)
            for fn in self.observers:
                fn(qp)
