"""The NMPC's QP (13) rewritten as a stagewise optimal-control QP (pure NumPy, no middleware).

The paper's QP is over the step d in the layout of ``formulation.Layout``: d = [x_0 .. x_N,
F_0 .. F_N-1, tau_0, tau_1], x_k = (q_k, v_k). The stagewise QP (``planner.qp.stagewise.StagewiseQP``) is over

    w = [x_0, u_0, x_1, u_1, ..., x_N],   u_k = (a_k, F_k, tau_k)   (tau_k only for k < 2)

with the accelerations a_k = (v_k+1 - v_k) / dt_k as inputs. The map d <-> w is a bijection
(v_k+1 = v_k + dt_k a_k), so both QPs have the same feasible set and the same optimum:

- the integration rows of stage k (semi-implicit or trapezoidal: their coefficient on q_k+1 is the
  identity, checked) and v_k+1 = v_k + dt_k a_k become the explicit dynamics
  x_k+1 = A_k x_k + B_k u_k + c_k;
- the initial-state rows become the fixed x_0;
- rows of stage k in (q_k, v_k, v_k+1, F_k, tau_k) (RNEA base rows, swing forces, friction cone,
  the torque rows at k = 0, 1) stay at stage k with v_k+1 substituted (its coefficient moves to
  v_k and, times dt_k, to a_k);
- rows at knot k+1 (contact height, tangential contact velocity, self-collision) belong to stage
  k+1 (they only read q_k+1, v_k+1); the box limits of knot k and of tau_k belong to stage k.

The cost P of the NMPC is diagonal (least squares on single variables), so H_k is diagonal; the
accelerations carry no cost.

Scaling: the QP is built in the scaled variables of the OSQP path (``Formulation.scaling``: d =
D d~, rows E A), with the accelerations in units of the joint-velocity scale per nominal dt: a
= (D_v / dt_nom) a~. x~_k+1 = D_x^-1 (A_k D_x x~_k + B_k D_u u~_k + c_k) keeps the dynamics exact.

Everything with a fixed sparsity: the pattern of every A_k, B_k, S_k = [C_k D_k] and H_k is built
once from the sparsity of the paper's A (CSC), and each QP's values come out of one ``bincount``
over the nonzeros of A (``values``). ``to_qp`` gives the same QP as a dense ``StagewiseQP`` (tests,
the NumPy reference, OSQP on identical data).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from services.planner.nmpc.formulation import N_TAU, NF, NX, Layout
from services.planner.qp.stagewise import INF, StagewiseQP
from shared.errors import FormulationError
from shared.robot.layout import NJ, NV

NA = NV                      #: accelerations per stage


KNOT_BLOCKS = ("contact_height", "contact_velocity", "collision")     # rows at knot k+1
STAGE_BLOCK_NAMES = ("id_base", "swing_force", "friction")            # rows of stage k


@dataclass
class StagewiseValues:
    """One QP's values in the flat pattern order (see ``NmpcStagewise``)."""

    A: np.ndarray
    B: np.ndarray
    S: np.ndarray
    H: np.ndarray
    x0: np.ndarray
    c: np.ndarray            #: (N nx,)
    h: np.ndarray            #: (n_w,)
    lo: np.ndarray           #: (n_rows,)
    up: np.ndarray


class _Scatter:
    """Accumulates contributions value[target] += coef * source[src] * dt[stage] ** dtpow."""

    def __init__(self):
        self.keys: list[tuple[int, int, int]] = []       # (stage, row, col) per contribution
        self.src: list[int] = []
        self.fac: list[float] = []
        self.stage: list[int] = []
        self.dtpow: list[int] = []

    def add(self, stage: int, row: int, col: int, src: int, fac: float, dtpow: int = 0) -> None:
        self.keys.append((stage, row, col))
        self.src.append(src)
        self.fac.append(fac)
        self.stage.append(stage)
        self.dtpow.append(dtpow)

    def finish(self, n_stages: int):
        """Unique (stage, row, col) in stage-major, row-major order: the pattern."""
        keys = np.array(self.keys, dtype=np.int64).reshape(-1, 3)
        uniq, inv = np.unique(keys, axis=0, return_inverse=True)
        self.target = inv.reshape(-1)
        self.n = len(uniq)
        self.src_a = np.array(self.src, dtype=np.int64)
        self.fac_a = np.array(self.fac)
        # the dt factor of each contribution: dt[stage], or 1 (index n_stages of [dt, 1])
        self.dt_idx = np.where(np.array(self.dtpow, dtype=bool), np.array(self.stage, dtype=np.int64), n_stages)
        ptr = np.searchsorted(uniq[:, 0], np.arange(n_stages + 1))
        return uniq[:, 1].copy(), uniq[:, 2].copy(), ptr

    def compile(self, n_src: int, n_dt: int) -> bool:
        """Use the compiled scatter (``wbmpc_native.Scatter``) when it is installed."""
        try:
            import wbmpc_native
        except ImportError:
            return False
        self._native = wbmpc_native.Scatter(self.target, self.src_a, self.fac_a, self.dt_idx, self.n, n_src, n_dt)
        return True

    def values(self, source: np.ndarray, dt1: np.ndarray, native: bool = True) -> np.ndarray:
        """``dt1``: the knot spacings with a 1 appended at index n_stages (and beyond)."""
        if native and getattr(self, "_native", None) is not None:
            return self._native.apply(source, dt1)
        wts = source[self.src_a] * self.fac_a
        wts *= dt1[self.dt_idx]
        return np.bincount(self.target, weights=wts, minlength=self.n)


class NmpcStagewise:
    """Pattern and value map from the NMPC's QP (CSC A of fixed sparsity) to the stagewise QP.

    ``A_csc``: the paper's constraint matrix (its sparsity; values are not used here);
    ``P_diag``: the diagonal of the (diagonal) Gauss-Newton Hessian; ``D``, ``E``: column and row
    scaling of the OSQP path; ``box_columns``: the z index of every box row (in order);
    ``dt_nominal``: the unit of the accelerations; ``hess_cols`` (N, c): the z columns of q_k+1
    (k = 0..N-1) on which each QP may add a Hessian block to P (``values``' ``hess``; the
    relaxed-barrier penalty, ``nmpc/barrier.py``): H_k+1 then has that block's pattern too.
    """

    def __init__(self, lay: Layout, A_csc: sp.csc_matrix, P_diag: np.ndarray, D: np.ndarray, E: np.ndarray,
                 box_columns: np.ndarray, dt_nominal: float, hess_cols: np.ndarray | None = None):
        self.lay = lay
        N = self.N = lay.n
        self.nx = NX
        self.nu = [NA + NF + (NJ if k < N_TAU else 0) for k in range(N)]
        self.n_w = (N + 1) * NX + sum(self.nu)
        self.D, self.E = np.asarray(D, float), np.asarray(E, float)
        A = A_csc.tocsc()
        A.sort_indices()
        rows = A.indices.astype(np.int64)
        cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
        self.nnz = len(rows)
        self.one = self.nnz                    # index of a constant 1.0 appended to the values
        dx = self.D[:NX]                       # the same at every knot (Formulation.scaling)
        for k in range(N + 1):
            assert np.array_equal(self.D[lay.x(k)], dx)
        self.Dx = dx
        self.Da = dx[NV:] / dt_nominal
        self._assign_rows(box_columns)
        self._build(rows, cols, np.asarray(P_diag, float))
        self._hess = None if hess_cols is None else self._hessian_blocks(np.asarray(hess_cols, dtype=np.int64))

    # ------------------------------------------------------------------ layout
    def _zcol(self, c: int) -> tuple[str, int, int]:
        """(kind, knot/stage, index) of z index c: kind q, v, F, tau."""
        L = self.lay
        if c < L.f0:
            k, i = divmod(c, NX)
            return ("q", k, i) if i < NV else ("v", k, i - NV)
        if c < L.t0:
            k, i = divmod(c - L.f0, NF)
            return "F", k, i
        k, i = divmod(c - L.t0, NJ)
        return "tau", k, i

    def _wcol(self, kind: str, i: int) -> int:
        """Local column in w_k of a variable of stage k."""
        return {"q": 0, "v": NV, "a": NX, "F": NX + NA, "tau": NX + NA + NF}[kind] + i

    def _assign_rows(self, box_columns: np.ndarray) -> None:
        """Stage and local row of every non-dynamics row of the paper's QP."""
        L, N = self.lay, self.N
        per_stage: list[list[int]] = [[] for _ in range(N + 1)]
        SR = L.stage_rows
        for k in range(N):
            base = L.r_stage + k * SR
            for name in STAGE_BLOCK_NAMES:
                a, b = L.block(name)
                per_stage[k] += list(range(base + a, base + b))
            if k < N_TAU:
                per_stage[k] += list(range(L.r_tau + k * NJ, L.r_tau + (k + 1) * NJ))
            if k == 0:
                per_stage[0] += list(range(L.r_cbf, L.r_cbf + L.n_cbf))
            for name in KNOT_BLOCKS:
                a, b = L.block(name)
                per_stage[k + 1] += list(range(base + a, base + b))
        for i, c in enumerate(box_columns):
            kind, k, _ = self._zcol(int(c))
            per_stage[k].append(L.r_box + i)
        self.row_stage = np.full(L.n_rows, -1, dtype=np.int64)
        self.row_local = np.full(L.n_rows, -1, dtype=np.int64)
        self.row_src = np.concatenate([np.array(r, dtype=np.int64) for r in per_stage])  #: paper row per stage row
        for s, rs in enumerate(per_stage):
            self.row_stage[rs] = s
            self.row_local[rs] = np.arange(len(rs))
        self.m = [len(r) for r in per_stage]
        self.n_rows = sum(self.m)
        self.dyn_rows = np.concatenate([np.arange(L.r_stage + k * SR, L.r_stage + k * SR + NV)
                                        for k in range(N)])

    def _build(self, rows: np.ndarray, cols: np.ndarray, P_diag: np.ndarray) -> None:
        L, N, E = self.lay, self.N, self.E
        Ad, Bd, Sd = _Scatter(), _Scatter(), _Scatter()
        Dxv = self.Dx
        SR = L.stage_rows
        q1 = []                                          # nonzeros that must be exactly 1
        for j in range(self.nnz):
            r, c = int(rows[j]), int(cols[j])
            if r < NX:                                   # initial state: x_0 fixed
                continue
            kind, kc, i = self._zcol(c)
            if L.r_stage <= r < L.r_tau and (r - L.r_stage) % SR < NV:
                k, ir = divmod(r - L.r_stage, SR)
                # q_k+1[ir] = l - J_q0 q_k - J_v0 v_k - J_v1 v_k+1,  v_k+1 = v_k + dt a_k (scaled)
                if kind == "q" and kc == k + 1:
                    if c - L.x(k + 1).start != ir:
                        raise FormulationError(f"integration row {ir} of stage {k} reads q_k+1[{i}]: not explicit")
                    q1.append(j)                         # the identity (``check``)
                    continue
                if kind == "F":
                    raise FormulationError("integration rows must not read the contact forces")
                f = -Dxv[i if kind == "q" else NV + i] / Dxv[ir]
                if kind == "q" and kc == k:
                    Ad.add(k, ir, i, j, f)
                elif kind == "v" and kc == k:
                    Ad.add(k, ir, NV + i, j, f)
                elif kind == "v" and kc == k + 1:
                    Ad.add(k, ir, NV + i, j, f)
                    Bd.add(k, ir, i, j, -self.Da[i] / Dxv[ir], dtpow=1)
                else:
                    raise FormulationError(f"integration row {ir} of stage {k} reads {kind}_{kc}")
                continue
            s, lr = int(self.row_stage[r]), int(self.row_local[r])
            if s < 0:
                raise FormulationError(f"row {r} has no stage")
            e = E[r]
            if kind in ("q", "v") and kc == s:
                Sd.add(s, lr, self._wcol(kind, i), j, e * self.D[c])
            elif kind in ("F", "tau") and kc == s:
                Sd.add(s, lr, self._wcol(kind, i), j, e * self.D[c])
            elif kind == "v" and kc == s + 1:           # v_s+1 = v_s + dt_s a_s
                Sd.add(s, lr, self._wcol("v", i), j, e * self.D[c])
                Sd.add(s, lr, self._wcol("a", i), j, e * self.Da[i], dtpow=1)
            else:
                raise FormulationError(f"row {r} (stage {s}) reads {kind}_{kc}: not stagewise")
        # v_k+1 = v_k + dt_k a_k (the identity of q_k in q_k+1 is in -J_q0 above)
        for k in range(N):
            for i in range(NV):
                Ad.add(k, NV + i, NV + i, self.one, 1.0)
                Bd.add(k, NV + i, i, self.one, self.Da[i] / Dxv[NV + i], dtpow=1)
        self.q1_nonzeros = np.array(q1, dtype=np.int64)
        if len(self.q1_nonzeros) != N * NV:
            raise FormulationError("the integration rows do not read q_k+1 once each")
        self.Ad, self.Bd, self.Sd = Ad, Bd, Sd
        self.A_pat = Ad.finish(N)
        self.B_pat = Bd.finish(N)
        self.S_pat = Sd.finish(N + 1)
        self.native = all([sc.compile(self.nnz + 1, N + 2) for sc in (Ad, Bd, Sd)])  #: compiled scatter
        # Hessian (diagonal) and gradient map
        hz = np.full(self.n_w, -1, dtype=np.int64)   # w index -> z index (-1: acceleration)
        self.woff = np.concatenate([[0], np.cumsum([NX + nu for nu in self.nu])])
        for k in range(N + 1):
            o = self.woff[k]
            hz[o:o + NX] = np.arange(L.x(k).start, L.x(k).stop)
            if k < N:
                hz[o + NX + NA:o + NX + NA + NF] = np.arange(L.F(k).start, L.F(k).stop)
                if k < N_TAU:
                    hz[o + NX + NA + NF:o + NX + NA + NF + NJ] = np.arange(L.tau(k).start, L.tau(k).stop)
        has = hz >= 0
        self.Dw = np.ones(self.n_w)
        self.Dw[has] = self.D[hz[has]]
        for k in range(N):
            o = self.woff[k] + NX
            self.Dw[o:o + NA] = self.Da
        H_rows, H_cols, H_ptr, H_vals = [], [], [0], []
        for k in range(N + 1):
            n_k = NX + (self.nu[k] if k < N else 0)
            o = self.woff[k]
            loc = np.nonzero(has[o:o + n_k])[0]
            H_rows.append(loc)
            H_cols.append(loc)
            H_vals.append(P_diag[hz[o + loc]] * self.Dw[o + loc] ** 2)
            H_ptr.append(H_ptr[-1] + len(loc))
        self.H_pat = (np.concatenate(H_rows), np.concatenate(H_cols), np.array(H_ptr))
        self.H_vals = np.concatenate(H_vals)
        # fixed gathers of ``values``, ``to_z`` and ``from_z``
        self._w_sel = np.flatnonzero(has)                 # w entries that are z entries
        self._z_sel = hz[self._w_sel]
        self._Dw_sel = self.Dw[self._w_sel]
        self._E_rows = self.E[self.row_src]
        self._Dq = np.tile(self.Dx[:NV], N)

    def _hessian_blocks(self, hess_cols: np.ndarray):
        """Widen the pattern of H_k+1 by the c x c block on q_k+1 of ``hess_cols`` (N, c) and
        return the map (positions in H's values, block row, block col, scale) of ``values``."""
        L, N = self.lay, self.N
        if hess_cols.shape[0] != N:
            raise FormulationError(f"hess_cols: {hess_cols.shape[0]} blocks for {N} stages")
        r, cc, ptr = self.H_pat
        c = hess_cols.shape[1]
        a, b = np.meshgrid(np.arange(c), np.arange(c), indexing="ij")
        a, b = a.reshape(-1), b.reshape(-1)
        new_r, new_c, new_v, new_ptr, pos = [], [], [], [0], []
        for j in range(N + 1):
            sl = slice(ptr[j], ptr[j + 1])
            entries = dict(zip(zip(r[sl].tolist(), cc[sl].tolist()), self.H_vals[sl].tolist()))
            if j >= 1:
                loc = hess_cols[j - 1] - L.q(j).start            # q_j is the start of x_j in w_j
                if np.any(loc < 0) or np.any(loc >= NV):
                    raise FormulationError("hess_cols: a block column outside q_k+1")
                for i in range(len(a)):
                    entries.setdefault((int(loc[a[i]]), int(loc[b[i]])), 0.0)
            keys = sorted(entries)
            index = {key: new_ptr[-1] + n for n, key in enumerate(keys)}
            if j >= 1:
                pos.append([index[(int(loc[a[i]]), int(loc[b[i]]))] for i in range(len(a))])
            new_r += [key[0] for key in keys]
            new_c += [key[1] for key in keys]
            new_v += [entries[key] for key in keys]
            new_ptr.append(new_ptr[-1] + len(keys))
        self.H_pat = (np.array(new_r, dtype=np.int64), np.array(new_c, dtype=np.int64), np.array(new_ptr))
        self.H_vals = np.array(new_v)
        scale = []
        for j in range(1, N + 1):
            Dq = self.Dw[self.woff[j]:self.woff[j] + NV]           # the scaling of q_j
            loc = hess_cols[j - 1] - L.q(j).start
            scale.append(Dq[loc[a]] * Dq[loc[b]])
        return np.array(pos, dtype=np.int64).reshape(-1), a, b, np.concatenate(scale)

    # ------------------------------------------------------------------ values
    def check(self, Ax: np.ndarray) -> None:
        """The integration rows' coefficient on q_k+1 is the identity (else not explicit)."""
        bad = np.nonzero(Ax[self.q1_nonzeros] != 1.0)[0]
        if len(bad):
            raise FormulationError(f"{len(bad)} coefficients of q_k+1 in the integration rows are not 1")

    def values(self, Ax: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray,
               dt: np.ndarray, native: bool = True, hess: np.ndarray | None = None) -> StagewiseValues:
        """The stagewise QP (scaled) of the paper's QP min 1/2 d'(P + blocks)d + q'd, l <= A d <= u
        (``native``: the compiled scatter when installed, else NumPy's ``bincount``; ``hess``: the
        (N, c, c) blocks on ``hess_cols``, or None)."""
        src = np.append(Ax, 1.0)
        N = self.N
        dt1 = np.ones(N + 2)
        dt1[:N] = dt
        c = np.zeros((N, NX))
        c[:, :NV] = (l[self.dyn_rows] / self._Dq).reshape(N, NV)
        x0 = l[:NX] / self.Dx
        h = np.zeros(self.n_w)
        h[self._w_sel] = q[self._z_sel] * self._Dw_sel
        e = self._E_rows
        H = self.H_vals
        if hess is not None:
            if self._hess is None:
                raise FormulationError("hess given to a stagewise map built without hess_cols")
            pos, a, b, scale = self._hess
            H = H.copy()
            H[pos] += hess[:, a, b].reshape(-1) * scale
        return StagewiseValues(self.Ad.values(src, dt1, native), self.Bd.values(src, dt1, native),
                               self.Sd.values(src, dt1, native),
                               H, x0, c.reshape(-1), h, e * l[self.row_src], e * u[self.row_src])

    def to_z(self, w: np.ndarray) -> np.ndarray:
        """The (unscaled) paper step d of a (scaled) stagewise w; the accelerations are implied."""
        d = np.zeros(self.lay.n_z)
        d[self._z_sel] = w[self._w_sel] * self._Dw_sel
        return d

    def from_z(self, d: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """The scaled w of a paper step d (a_k = (v_k+1 - v_k) / dt_k)."""
        w = np.zeros(self.n_w)
        w[self._w_sel] = d[self._z_sel] / self._Dw_sel
        L = self.lay
        for k in range(self.N):
            o = self.woff[k] + NX
            w[o:o + NA] = (d[L.v(k + 1)] - d[L.v(k)]) / dt[k] / self.Da
        return w

    # ------------------------------------------------------------------ dense form
    def to_qp(self, v: StagewiseValues) -> StagewiseQP:
        """The same QP as a dense ``StagewiseQP``."""
        N = self.N

        def dense(pat, vals, shapes):
            r, cc, ptr = pat
            out = []
            for k, shp in enumerate(shapes):
                M = np.zeros(shp)
                sl = slice(ptr[k], ptr[k + 1])
                M[r[sl], cc[sl]] = vals[sl]
                out.append(M)
            return out

        ns = [NX + nu for nu in self.nu] + [NX]
        A = dense(self.A_pat, v.A, [(NX, NX)] * N)
        B = dense(self.B_pat, v.B, [(NX, nu) for nu in self.nu])
        S = dense(self.S_pat, v.S, [(m, n) for m, n in zip(self.m, ns)])
        H = dense(self.H_pat, v.H, [(n, n) for n in ns])
        rs = np.concatenate([[0], np.cumsum(self.m)])
        h = [v.h[self.woff[k]:self.woff[k] + ns[k]] for k in range(N + 1)]
        lo = [v.lo[rs[k]:rs[k + 1]] for k in range(N + 1)]
        up = [v.up[rs[k]:rs[k + 1]] for k in range(N + 1)]
        return StagewiseQP(v.x0.copy(), A, B, list(v.c.reshape(N, NX)), [s[:, :NX] for s in S],
                           [s[:, NX:] for s in S[:N]], lo, up, H, h)

    # ------------------------------------------------------------------ general sparse form
    def _sparse_structure(self):
        """COO (rows, cols) of the general sparse form and the permutation to CSC order."""
        N, woff = self.N, self.woff
        rs = np.concatenate([[0], np.cumsum(self.m)])
        r_dyn, r_st = NX, NX + N * NX
        rows, cols = [np.arange(NX)], [np.arange(NX)]                       # x_0 = x0
        for pat, is_b in ((self.A_pat, False), (self.B_pat, True)):
            r, c, ptr = pat
            k = np.repeat(np.arange(N), np.diff(ptr))
            rows.append(r_dyn + k * NX + r)
            cols.append(woff[k] + (NX if is_b else 0) + c)
        k = np.repeat(np.arange(N), NX)
        rows.append(r_dyn + np.arange(N * NX))                              # - x_k+1
        cols.append(woff[k + 1] + np.tile(np.arange(NX), N))
        r, c, ptr = self.S_pat
        k = np.repeat(np.arange(N + 1), np.diff(ptr))
        rows.append(r_st + rs[k] + r)
        cols.append(woff[k] + c)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        shape = (r_st + self.n_rows, self.n_w)
        M = sp.coo_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=shape).tocsc()
        M.sort_indices()
        perm = M.data.astype(np.int64) - 1
        r, c, ptr = self.H_pat
        k = np.repeat(np.arange(N + 1), np.diff(ptr))
        Hr, Hc = woff[k] + r, woff[k] + c
        return M, perm, (Hr, Hc)

    def to_sparse(self, v: StagewiseValues):
        """(P, q, A, l, u) over w (scaled) for a general QP solver: rows [x_0 = x0 | dynamics |
        stage rows], the same as ``to_qp(v).to_sparse()`` but with a fixed sparsity (values that
        are zero stay stored), so that consecutive QPs can be value updates."""
        if not hasattr(self, "_sp"):
            self._sp = self._sparse_structure()
        M, perm, (Hr, Hc) = self._sp
        vals = np.concatenate([np.ones(NX), v.A, v.B, -np.ones(self.N * NX), v.S])
        A = M.copy()
        A.data = vals[perm]
        P = sp.csc_matrix((v.H, (Hr, Hc)), shape=(self.n_w, self.n_w))
        l = np.concatenate([v.x0, -v.c, np.clip(v.lo, -INF, INF)])
        u = np.concatenate([v.x0, -v.c, np.clip(v.up, -INF, INF)])
        return P, v.h.copy(), A, l, u
