"""Stagewise optimal-control QP (pure NumPy).

    min   sum_k<N 1/2 [x_k; u_k]^T H_k [x_k; u_k] + h_k^T [x_k; u_k]  +  1/2 x_N^T H_N x_N + h_N^T x_N
    s.t.  x_0 = x0                                   (fixed)
          x_k+1 = A_k x_k + B_k u_k + c_k            k < N   (hard equalities)
          lo_k <= C_k x_k + D_k u_k <= up_k          k < N
          lo_N <= C_N x_N <= up_N

States x_k have a fixed size nx; inputs u_k (size nu_k) and stage constraints (m_k rows) may differ
per stage (nu_k = 0 or m_k = 0 allowed). H_k is the (Gauss-Newton, PSD) Hessian in the order
(x_k, u_k). Infinite bounds are allowed (clipped at ``INF`` like OSQP does).

Flat layout ("w"): [x_0, u_0, x_1, u_1, ..., x_N-1, u_N-1, x_N]; constraint rows: stage 0's rows,
stage 1's, ..., the terminal rows. ``to_sparse`` writes the same QP as a general sparse QP
(variables w, the rows x_0 = x0 and the dynamics as equalities, then the stage rows) for OSQP.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from shared.errors import FormulationError

INF = 1e30        #: OSQP_INFTY: bounds beyond are treated as infinite


@dataclass
class StagewiseQP:
    x0: np.ndarray
    A: list[np.ndarray]          #: N x (nx, nx)
    B: list[np.ndarray]          #: N x (nx, nu_k)
    c: list[np.ndarray]          #: N x (nx,)
    C: list[np.ndarray]          #: N+1 x (m_k, nx)
    D: list[np.ndarray]          #: N x (m_k, nu_k)
    lo: list[np.ndarray]         #: N+1 x (m_k,)
    up: list[np.ndarray]         #: N+1 x (m_k,)
    H: list[np.ndarray]          #: N x (nx+nu_k, nx+nu_k), then (nx, nx) terminal
    h: list[np.ndarray]          #: N x (nx+nu_k,), then (nx,)
    _offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self.validate()
        off = [0]
        for k in range(self.N):
            off.append(off[-1] + self.nx + self.nu[k])
        self._offsets = np.array(off)

    # ------------------------------------------------------------------ sizes
    @property
    def N(self) -> int:
        return len(self.A)

    @property
    def nx(self) -> int:
        return len(self.x0)

    @property
    def nu(self) -> list[int]:
        return [b.shape[1] for b in self.B]

    @property
    def m(self) -> list[int]:
        return [c.shape[0] for c in self.C]

    @property
    def n_w(self) -> int:
        return (self.N + 1) * self.nx + sum(self.nu)

    @property
    def n_rows(self) -> int:
        return sum(self.m)

    def validate(self) -> None:
        """Sizes of every block consistent (FormulationError naming the first that is not), lo <= up."""
        N, nx = len(self.A), len(self.x0)

        def need(ok: bool, what: str) -> None:
            if not ok:
                raise FormulationError(f"stagewise QP (N {N}, nx {nx}): {what}")

        need(len(self.B) == len(self.c) == len(self.D) == N, "A, B, c and D must have N blocks")
        need(len(self.C) == len(self.lo) == len(self.up) == len(self.H) == len(self.h) == N + 1,
             "C, lo, up, H and h must have N + 1 blocks")
        for k in range(N):
            nu = self.B[k].shape[1]
            m = self.C[k].shape[0]
            need(self.A[k].shape == (nx, nx) and self.B[k].shape == (nx, nu) and self.c[k].shape == (nx,),
                 f"stage {k}: A must be (nx, nx), B (nx, nu), c (nx,)")
            need(self.C[k].shape == (m, nx) and self.D[k].shape == (m, nu), f"stage {k}: C must be (m, nx), D (m, nu)")
            need(self.lo[k].shape == (m,) and self.up[k].shape == (m,), f"stage {k}: lo and up must be (m,)")
            need(self.H[k].shape == (nx + nu, nx + nu) and self.h[k].shape == (nx + nu,),
                 f"stage {k}: H must be (nx + nu, nx + nu), h (nx + nu,)")
        m = self.C[N].shape[0]
        need(self.C[N].shape == (m, nx) and self.lo[N].shape == (m,) and self.up[N].shape == (m,),
             "terminal stage: C must be (m, nx), lo and up (m,)")
        need(self.H[N].shape == (nx, nx) and self.h[N].shape == (nx,), "terminal stage: H must be (nx, nx), h (nx,)")
        for k, (lo, up) in enumerate(zip(self.lo, self.up)):
            need(bool(np.all(lo <= up)), f"stage {k}: lo > up")

    # ------------------------------------------------------------------ flat layout
    def xs(self, k: int) -> slice:
        o = self._offsets[k]
        return slice(o, o + self.nx)

    def us(self, k: int) -> slice:
        o = self._offsets[k] + self.nx
        return slice(o, o + self.nu[k])

    def ws(self, k: int) -> slice:
        """[x_k; u_k] (k < N) or x_N."""
        o = self._offsets[k]
        return slice(o, o + self.nx + (self.nu[k] if k < self.N else 0))

    def row_slices(self) -> list[slice]:
        r = np.concatenate([[0], np.cumsum(self.m)])
        return [slice(int(r[k]), int(r[k + 1])) for k in range(self.N + 1)]

    def stage_matrix(self, k: int) -> np.ndarray:
        """[C_k D_k] (or C_N)."""
        return np.hstack([self.C[k], self.D[k]]) if k < self.N else self.C[k]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.clip(np.concatenate(self.lo), -INF, INF)
        up = np.clip(np.concatenate(self.up), -INF, INF)
        return lo, up

    def rollout(self, u: list[np.ndarray]) -> np.ndarray:
        """Flat w from the inputs by the dynamics from x0."""
        w = np.zeros(self.n_w)
        x = self.x0.copy()
        for k in range(self.N):
            w[self.xs(k)] = x
            w[self.us(k)] = u[k]
            x = self.A[k] @ x + self.B[k] @ u[k] + self.c[k]
        w[self.xs(self.N)] = x
        return w

    # ------------------------------------------------------------------ evaluation
    def cost(self, w: np.ndarray) -> float:
        f = 0.0
        for k in range(self.N + 1):
            s = w[self.ws(k)]
            f += 0.5 * s @ self.H[k] @ s + self.h[k] @ s
        return float(f)

    def constraint_values(self, w: np.ndarray) -> np.ndarray:
        return np.concatenate([self.stage_matrix(k) @ w[self.ws(k)] for k in range(self.N + 1)])

    def dynamics_residual(self, w: np.ndarray) -> float:
        r = np.abs(w[self.xs(0)] - self.x0).max(initial=0.0)
        for k in range(self.N):
            d = self.A[k] @ w[self.xs(k)] + self.B[k] @ w[self.us(k)] + self.c[k] - w[self.xs(k + 1)]
            r = max(r, float(np.abs(d).max(initial=0.0)))
        return float(r)

    def reduced_gradient(self, w: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Gradient of the Lagrangian in the inputs with the costates eliminated (dual residual).

        With g = H w + h + C^T y per stage and costates lambda_N = g_xN, lambda_k = g_xk + A_k^T
        lambda_k+1, the stationarity in every x_k (k >= 1) holds by construction and the
        remainder is r_k = g_uk + B_k^T lambda_k+1 (concatenated over k).
        """
        rs = self.row_slices()
        g = []
        for k in range(self.N + 1):
            s = w[self.ws(k)]
            g.append(self.H[k] @ s + self.h[k] + self.stage_matrix(k).T @ y[rs[k]])
        lam = g[self.N]
        out = []
        for k in range(self.N - 1, -1, -1):
            out.append(g[k][self.nx:] + self.B[k].T @ lam)
            lam = g[k][:self.nx] + self.A[k].T @ lam
        return np.concatenate(out[::-1]) if out else np.zeros(0)

    # ------------------------------------------------------------------ general sparse form
    def to_sparse(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """(P, q, A, l, u) over w: rows [x_0 = x0 | dynamics (N nx) | stage rows]."""
        n, nx, N = self.n_w, self.nx, self.N
        Pb = sp.lil_matrix((n, n))
        q = np.zeros(n)
        for k in range(N + 1):
            s = self.ws(k)
            Pb[s, s] = self.H[k]
            q[s] = self.h[k]
        rows = [sp.csr_matrix((np.ones(nx), (np.arange(nx), np.arange(nx))), shape=(nx, n))]
        lo = [self.x0]
        up = [self.x0]
        for k in range(N):
            R = sp.lil_matrix((nx, n))
            R[:, self.xs(k)] = self.A[k]
            R[:, self.us(k)] = self.B[k]
            R[:, self.xs(k + 1)] = -np.eye(nx)
            rows.append(R.tocsr())
            lo.append(-self.c[k])
            up.append(-self.c[k])
        for k in range(N + 1):
            R = sp.lil_matrix((self.m[k], n))
            R[:, self.ws(k)] = self.stage_matrix(k)
            rows.append(R.tocsr())
        lo_s, up_s = self.bounds()
        Asp = sp.vstack(rows).tocsc()
        return Pb.tocsc(), q, Asp, np.concatenate(lo + [lo_s]), np.concatenate(up + [up_s])

