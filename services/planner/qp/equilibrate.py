"""Ruiz equilibration of a stagewise QP that keeps its stage structure (pure NumPy, no middleware).

The QP (``planner.qp.stagewise``, values in the flat pattern order of ``nmpc.stagewise_map``) is
rewritten in the variables w = D w~, one scale per entry of w = (x_0, u_0, ..., x_N), with the stage
rows scaled by E and the cost by c:

    H~_k = c D_k H_k D_k,   h~ = c D h,   S~_k = E_k S_k D_k,   [lo, up]~ = E [lo, up]
    A~_k = D_x,k+1^-1 A_k D_x,k,   B~_k = D_x,k+1^-1 B_k D_u,k,   c~_k = D_x,k+1^-1 c_k,   x~_0 = D_x,0^-1 x_0

so it is again stagewise, on the same sparsity patterns, with the dynamics exact; a solution maps
back as w = D w~, y = E y~ / c, z = z~ / E (``result_out``; a dual warm start in as y~ = c y / E). D and E come from
``iters`` Ruiz passes over [H S^T; S]: each column (variable) is divided by the square root of its
largest magnitude in H and S, each stage row by that of its largest in S (magnitudes below 1e-4 are
left alone, as OSQP does). The dynamics take no part: the Riccati recursion solves them exactly
whatever their scaling. c is OSQP's cost scaling, 1 / max(mean of the columns' largest magnitude
in H~, |h~|_inf). Infinite bounds (|b| >= ``INF``) stay infinite.

OSQP equilibrates its problem this way (its ``scaling`` setting) and the Riccati-ADMM path did not:
after 20 iterations its dual residual was ~6x OSQP's on the same QPs.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from services.planner.qp.stagewise import INF
from shared.errors import WbmpcError

SMALL = 1e-4            #: a column or row whose largest magnitude is below this is not scaled


def _global(pat, row_off: np.ndarray, col_off: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global (row, column) of every entry of a per-stage pattern (rows, cols, ptr)."""
    r, c, ptr = (np.asarray(a, dtype=np.int64) for a in pat)
    stage = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
    return r + row_off[stage], c + col_off[stage]


class _Maxima:
    """The largest value per index of a fixed index array, by one ``maximum.reduceat``."""

    def __init__(self, index: np.ndarray, n: int):
        self.order = np.argsort(index, kind="stable")
        sorted_ = index[self.order]
        self.present, self.starts = np.unique(sorted_, return_index=True)
        self.n = n

    def __call__(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n)
        if len(self.order):
            out[self.present] = np.maximum.reduceat(values[self.order], self.starts)
        return out


RECOMPUTE_EVERY = 10    #: :meth:`StagewiseScaling.scaled`: D, E, c from every this-many-th QP


class StagewiseScaling:
    """D, E and c of one QP (:meth:`compute`), the scaled values (:meth:`scale`, or :meth:`scaled`
    for a sequence of QPs) and the maps of the solution and of the duals (module doc), for the QPs of
    a stagewise map ``st`` (``nmpc.stagewise_map.NmpcStagewise``: sizes, offsets and patterns).

    A sequence (the planner's QPs, one per tick) takes its D, E, c from every ``every``-th QP
    (:meth:`scaled`): the QP changes little from one tick to the next, and any positive scaling gives
    the same problem, so the ~0.5 ms of :meth:`compute` is paid once in ``every`` QPs and the per-value
    products (~0.04 ms) at each."""

    def __init__(self, st, iters: int = 1, every: int = RECOMPUTE_EVERY):
        if iters < 1:
            raise WbmpcError(f"Ruiz iterations {iters}: must be >= 1 (0 means no scaling object)")
        if every < 1:
            raise WbmpcError(f"recompute every {every} QPs: must be >= 1")
        self.iters, self.every = int(iters), int(every)
        N, nx = int(st.N), int(st.nx)
        woff = np.append(np.asarray(st.woff, dtype=np.int64), int(st.n_w))   # stage starts, then the end
        roff = np.concatenate([[0], np.cumsum([int(x) for x in st.m])]).astype(np.int64)
        self.n_w, self.n_rows, self.N, self.nx = int(woff[-1]), int(roff[-1]), N, nx
        self.SR, self.SC = _global(st.S_pat, roff, woff)
        self.HR, self.HC = _global(st.H_pat, woff, woff)
        self.AR, self.AC = _global(st.A_pat, woff[1:], woff)          # rows: x_k+1, columns: x_k
        self.BR, self.BC = _global(st.B_pat, woff[1:], woff + nx)     # columns: u_k
        self.xidx = (woff[:N + 1, None] + np.arange(nx)[None, :]).ravel()   # the x_k entries of w, k = 0..N
        self._col = _Maxima(np.concatenate([self.SC, self.HC]), self.n_w)
        self._row = _Maxima(self.SR, self.n_rows)
        self._hcol = _Maxima(self.HC, self.n_w)
        self.D = np.ones(self.n_w)
        self.E = np.ones(self.n_rows)
        self.c = 1.0
        self._f: dict | None = None
        self._seen = 0                   # QPs of the sequence taken by scaled() since reset()

    def reset(self) -> None:
        """A new sequence: the next :meth:`scaled` QP computes D, E, c again."""
        self._seen = 0

    def scaled(self, v):
        """QP ``v`` of a sequence, scaled (D, E, c computed from it if it is the first since
        :meth:`reset` or the ``every``-th since the last computation)."""
        if self._seen % self.every == 0:
            self.compute(v)
        self._seen += 1
        return self.scale(v)

    def compute(self, v) -> None:
        """D, E, c of the QP with values ``v`` (``StagewiseValues``)."""
        D, E = np.ones(self.n_w), np.ones(self.n_rows)
        aS, aH = np.abs(v.S), np.abs(v.H)
        for _ in range(self.iters):
            s = aS * E[self.SR] * D[self.SC]
            col = self._col(np.concatenate([s, aH * D[self.HR] * D[self.HC]]))
            row = self._row(s)
            col[col < SMALL] = 1.0
            row[row < SMALL] = 1.0
            D /= np.sqrt(col)
            E /= np.sqrt(row)
        hmax = self._hcol(aH * D[self.HR] * D[self.HC])
        self.c = c = 1.0 / max(float(np.mean(hmax)), float(np.max(np.abs(v.h * D), initial=0.0)), SMALL)
        self.D, self.E = D, E
        # the factor of every value, so that scaling a QP is one product per array
        Dx = D[self.xidx].reshape(self.N + 1, self.nx)
        self._f = {"A": D[self.AC] / D[self.AR], "B": D[self.BC] / D[self.BR], "S": E[self.SR] * D[self.SC],
                   "H": c * D[self.HR] * D[self.HC], "h": c * D, "x0": 1.0 / Dx[0], "c": (1.0 / Dx[1:]).ravel()}

    def scale(self, v):
        """The values of QP ``v`` scaled by the D, E, c of the last :meth:`compute` (any QP on the same
        patterns: the scaled QP is equivalent whatever D, E, c are; they only need to suit it), as a new
        ``StagewiseValues``-like object, ``v`` untouched."""
        f, E = self._f, self.E

        def bound(b):
            return np.where(np.abs(b) >= INF, b, b * E)

        return type(v)(A=v.A * f["A"], B=v.B * f["B"], S=v.S * f["S"], H=v.H * f["H"], x0=v.x0 * f["x0"],
                       c=v.c * f["c"], h=v.h * f["h"], lo=bound(v.lo), up=bound(v.up))

    def w_out(self, w: np.ndarray) -> np.ndarray:
        """The original variables of a scaled solution."""
        return w * self.D

    def y_out(self, y: np.ndarray) -> np.ndarray:
        """The original stage-row duals of the scaled ones."""
        return y * self.E / self.c

    def result_out(self, res):
        """An ADMM result (``AdmmResult``) of the scaled QP with its step, duals and stage values in
        the original units (w = D w~, y = E y~ / c, z = z~ / E); its residuals stay the scaled QP's."""
        return dataclasses.replace(res, w=self.w_out(res.w), y=self.y_out(res.y), z=res.z / self.E)

    def y_in(self, y: np.ndarray) -> np.ndarray:
        """The scaled duals of original ones (a warm start)."""
        return y * self.c / self.E
