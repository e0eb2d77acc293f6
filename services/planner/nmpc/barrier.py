"""The relaxed-barrier penalty on the self-collision rows: the third way of handling (10) (the
baseline of the paper's Fig. 7), pure NumPy.

With ``planner.nmpc.collision_method: barrier`` the rows h_ik(q_k+1) >= 0 of (10) leave the
constraint set (their bounds become -inf, +inf: still evaluated, no longer enforced) and the cost
gains mu sum_k sum_i B(h_ik) with the relaxed logarithmic barrier (order 2)

    B(h) = -ln h                                          h > delta
    B(h) = 1/2 ((h - 2 delta) / delta)^2 - 1/2 - ln delta    h <= delta

which is twice continuously differentiable at delta and defined for every h (a violated row
costs a finite, quadratically growing amount instead of being infeasible). In the SQP step the
penalty enters the QP as its Gauss-Newton model: gradient mu B'(h) J and Hessian
mu B''(h) J^T J (B'' > 0 everywhere, so the QP stays convex), J = dh/dq_k+1 from the constraint
Jacobian that the linearisation already computes. The term mu B'(h) d^2h/dq^2 of the exact
Hessian is left out, as Gauss-Newton does with every residual here.
"""
from __future__ import annotations

import numpy as np

from shared.errors import FormulationError


def relaxed_log_barrier(h: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B(h), B'(h), B''(h)) elementwise; ``delta`` > 0 [the unit of h]."""
    if not delta > 0.0:
        raise FormulationError(f"relaxed barrier: delta must be > 0, got {delta}")
    h = np.asarray(h, dtype=float)
    inside = h > delta
    hs = np.where(inside, h, delta)
    s = (h - 2.0 * delta) / delta
    B = np.where(inside, -np.log(hs), 0.5 * s * s - 0.5 - np.log(delta))
    dB = np.where(inside, -1.0 / hs, s / delta)
    d2B = np.where(inside, 1.0 / (hs * hs), 1.0 / (delta * delta))
    return B, dB, d2B


class CollisionBarrier:
    """The penalty's value, gradient and Gauss-Newton Hessian blocks for the collision rows of the
    NMPC, from the rows' values and Jacobian as the linearisation leaves them.

    ``rows``: (N, m) global constraint row of collision row i at stage k (its knot is k + 1);
    ``q_cols``: (N, c) global z column of the c entries of q_k+1 that any collision row can read
    (the block columns); ``positions``: (N, m, c) index into the value array of A's nonzeros (the
    value order of ``Nmpc.vals``) of dh_ik / dq_k+1[c], or -1 where the entry is structurally zero.
    """

    def __init__(self, rows: np.ndarray, q_cols: np.ndarray, positions: np.ndarray, mu: float, delta: float):
        self.rows, self.q_cols = rows, q_cols
        self.mu, self.delta = float(mu), float(delta)
        self._has = positions >= 0
        self._pos = np.where(self._has, positions, 0)
        self.J = np.zeros(positions.shape)          #: dh/dq_k+1 on the block columns, (N, m, c)

    def value(self, G: np.ndarray) -> float:
        """mu sum B(h) at the constraint values G."""
        return self.mu * float(relaxed_log_barrier(G[self.rows], self.delta)[0].sum())

    def model(self, G: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At the linearisation point (constraint values G, A's nonzeros ``vals``): the gradient on
        the block columns (N, c) and the Hessian blocks (N, c, c), both in the units of z."""
        _, dB, d2B = relaxed_log_barrier(G[self.rows], self.delta)
        J = self.J
        np.multiply(vals[self._pos], self._has, out=J)
        grad = self.mu * np.einsum("km,kmc->kc", dB, J)
        hess = self.mu * np.einsum("kma,km,kmb->kab", J, d2B, J)
        return grad, hess
