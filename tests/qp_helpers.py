"""Test helpers for the generic stagewise QP code (``services/planner/qp/``)."""
from __future__ import annotations

import numpy as np

from services.planner.qp.stagewise import StagewiseQP


def random_qp(rng: np.random.Generator, N: int = 10, nx: int = 4, nu: int | list[int] = 2,
              m: int | list[int] = 4, m_terminal: int = 2, n_eq: int = 1, strongly_convex: bool = True,
              density: float = 1.0, diagonal_hessian: bool = False) -> StagewiseQP:
    """A random well-posed stagewise QP: feasible by construction (bounds around a rollout).

    Rows per stage: ``n_eq`` equality rows (l == u), the rest box rows with some one-sided
    (infinite) bounds. ``strongly_convex`` makes every H_k positive definite (unique optimum);
    otherwise H_k = M^T M is a rank-deficient Gauss-Newton Hessian. ``density`` < 1 keeps that
    fraction of the entries of B, C, D and of A's off-diagonal (every row keeps one entry), for
    benchmarks against sparse solvers at realistic nonzero counts; ``diagonal_hessian`` gives
    positive diagonal H_k (as the NMPC's least-squares cost on single variables).
    """

    def sparsify(M, keep_diag=False):
        if density >= 1.0 or M.size == 0:
            return M
        mask = rng.random(M.shape) < density
        mask[np.arange(M.shape[0]), rng.integers(0, M.shape[1], M.shape[0])] = True
        if keep_diag:
            np.fill_diagonal(mask, True)
        return M * mask

    nus = [nu] * N if isinstance(nu, int) else list(nu)
    ms = [m] * N if isinstance(m, int) else list(m)
    ms = ms + [m_terminal]
    A, B, c, C, D, lo, up, H, h = [], [], [], [], [], [], [], [], []
    for k in range(N):
        Ak = np.eye(nx) + sparsify(0.1 * rng.standard_normal((nx, nx)), keep_diag=True)
        A.append(Ak / max(1.0, np.abs(np.linalg.eigvals(Ak)).max()))
        B.append(sparsify(rng.standard_normal((nx, nus[k])) * 0.5))
        c.append(0.1 * rng.standard_normal(nx))
    x0 = rng.standard_normal(nx)
    qp_u = [0.3 * rng.standard_normal(nus[k]) for k in range(N)]
    for k in range(N + 1):
        n_k = nx + (nus[k] if k < N else 0)
        if diagonal_hessian:
            Hk = np.diag(0.1 + rng.random(n_k))
        else:
            M = rng.standard_normal((max(1, n_k - (0 if strongly_convex else 2)), n_k))
            Hk = M.T @ M / n_k
        if strongly_convex and not diagonal_hessian:
            Hk += 0.1 * np.eye(n_k)
        H.append(Hk)
        h.append(rng.standard_normal(n_k))
        C.append(sparsify(rng.standard_normal((ms[k], nx))))
        if k < N:
            D.append(sparsify(rng.standard_normal((ms[k], nus[k]))))
    # bounds around a feasible trajectory
    tmp = StagewiseQP(x0, A, B, c, C, D, [np.zeros(mk) for mk in ms], [np.zeros(mk) for mk in ms], H, h)
    w = tmp.rollout(qp_u)
    rs = tmp.row_slices()
    vals = tmp.constraint_values(w)
    for k in range(N + 1):
        v = vals[rs[k]]
        mk = len(v)
        lk = v - 0.05 - 0.5 * rng.random(mk)
        uk = v + 0.05 + 0.5 * rng.random(mk)
        ne = min(n_eq, mk, nus[k] if k < N else 0)
        lk[:ne] = v[:ne]
        uk[:ne] = v[:ne]
        for i in range(ne, mk):             # some one-sided rows
            r = rng.random()
            if r < 0.2:
                lk[i] = -np.inf
            elif r < 0.4:
                uk[i] = np.inf
        lo.append(lk)
        up.append(uk)
    return StagewiseQP(x0, A, B, c, C, D, lo, up, H, h)
