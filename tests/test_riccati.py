"""ADMM with a Riccati x-update (services/planner/qp): NumPy reference, compiled backend, OSQP."""
from __future__ import annotations

import re
import threading

import numpy as np
import pytest
import scipy.sparse as sp

from services.planner.qp.admm_riccati import (RHO_EQ_OVER_RHO_INEQ, RHO_MIN, CompiledRiccatiAdmm,
                                              NumpyRiccatiAdmm, PatternRiccatiAdmm, qp_patterns, rho_vector)
from services.planner.qp.stagewise import StagewiseQP
from shared.errors import WbmpcError
from qp_helpers import random_qp

import wbmpc_native  # noqa: E402  built by the set-up step (make): its absence is a failure, not a skip

CASES = {
    "uniform": dict(N=10, nx=4, nu=2, m=4, n_eq=1),
    "ragged": dict(N=12, nx=5, nu=[3] * 6 + [2] * 5 + [0], m=[4] * 11 + [0], n_eq=1),
    "gauss_newton": dict(N=8, nx=6, nu=3, m=5, n_eq=2, strongly_convex=False),
    "no_rows": dict(N=6, nx=3, nu=2, m=0, m_terminal=0, n_eq=0),
}


def test_rho_vector_follows_osqp():
    lo = np.array([0.0, -1.0, -np.inf, -1e31, 2.0])
    up = np.array([0.0, 1.0, 3.0, 1e31, 2.0 + 1e-6])
    r = rho_vector(np.clip(lo, -1e30, 1e30), np.clip(up, -1e30, 1e30), 0.1)
    assert np.allclose(r, [0.1 * RHO_EQ_OVER_RHO_INEQ, 0.1, 0.1, RHO_MIN, 0.1 * RHO_EQ_OVER_RHO_INEQ])


@pytest.mark.parametrize("case", ["uniform", "ragged"])
def test_riccati_x_update_is_the_equality_constrained_minimiser(case):
    """One x-update against a dense KKT solve of the same equality-constrained QP."""
    qp = random_qp(np.random.default_rng(3), **CASES[case])
    ref = NumpyRiccatiAdmm(rho=0.7, sigma=1e-3)
    ref.factor(qp)
    rng = np.random.default_rng(4)
    g = [rng.standard_normal(len(h)) for h in qp.h]
    w = ref.solve_x(qp, g)
    P, _, A, l, _ = qp.to_sparse()
    n_eq = qp.nx * (qp.N + 1)
    S = A[n_eq:].toarray()
    Q = P.toarray() + ref.sigma * np.eye(qp.n_w) + S.T @ (ref.rho_vec[:, None] * S)
    E = A[:n_eq].toarray()
    K = np.block([[Q, E.T], [E, np.zeros((n_eq, n_eq))]])
    sol = np.linalg.solve(K, np.concatenate([-np.concatenate(g), l[:n_eq]]))
    assert np.abs(w - sol[:qp.n_w]).max() < 1e-9
    assert qp.dynamics_residual(w) < 1e-12


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("iters", [1, 7, 40])
def test_compiled_equals_numpy_reference(case, iters):
    rng = np.random.default_rng(10 + iters)
    qp = random_qp(rng, **CASES[case])
    w0 = rng.standard_normal(qp.n_w)
    y0 = rng.standard_normal(qp.n_rows)
    a, b = NumpyRiccatiAdmm(rho=0.1, sigma=1e-6, alpha=1.6), CompiledRiccatiAdmm(rho=0.1, sigma=1e-6, alpha=1.6)
    a.factor(qp)
    b.factor(qp)
    ra, rb = a.solve(qp, iters, w0, y0), b.solve(qp, iters, w0, y0)
    scale = max(1.0, np.abs(ra.y).max(initial=0.0))
    assert np.abs(ra.w - rb.w).max() < 1e-9
    assert np.abs(ra.z - rb.z).max(initial=0.0) < 1e-9
    assert np.abs(ra.y - rb.y).max(initial=0.0) < 1e-9 * scale
    assert abs(ra.primal_res - rb.primal_res) < 1e-9
    assert abs(ra.dual_res - rb.dual_res) < 1e-9 * scale
    assert abs(ra.dynamics_res - rb.dynamics_res) < 1e-12


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("case", ["uniform", "ragged"])
def test_converges_to_osqp_optimum(case, seed, osqp_exact):
    qp = random_qp(np.random.default_rng(seed), **CASES[case])
    x_ref = osqp_exact(*qp.to_sparse(), eps=1e-12)
    b = CompiledRiccatiAdmm(rho=1.0, sigma=1e-6, alpha=1.6)
    b.factor(qp)
    res = b.solve(qp, 50000)
    assert np.abs(res.w - x_ref).max() < 1e-6
    assert res.primal_res < 1e-6 and res.dual_res < 1e-6
    assert abs(qp.cost(res.w) - qp.cost(x_ref)) < 1e-6 * max(1.0, abs(qp.cost(x_ref)))


@pytest.mark.parametrize("case", list(CASES))
def test_dynamics_hold_at_every_iterate(case):
    rng = np.random.default_rng(7)
    qp = random_qp(rng, **CASES[case])
    for impl in (NumpyRiccatiAdmm(), CompiledRiccatiAdmm()):
        impl.factor(qp)
        # an arbitrary (dynamically infeasible) warm start: its inputs are rolled out from x0
        res = impl.solve(qp, 60, rng.standard_normal(qp.n_w), None, record=True)
        scale = max(1.0, np.abs(res.w).max())
        assert res.history["dynamics_res"].max() < 1e-12 * scale
        assert res.dynamics_res < 1e-12 * scale


def test_warm_start_reduces_residuals(osqp_exact):
    """The next QP (perturbed x0, h) from the previous solution beats a cold start at equal iterations."""
    rng = np.random.default_rng(5)
    qp = random_qp(rng, N=15, nx=6, nu=3, m=5, n_eq=1)
    b = CompiledRiccatiAdmm(rho=0.5)
    b.factor(qp)
    prev = b.solve(qp, 400)
    qp2 = StagewiseQP(qp.x0 + 0.01 * rng.standard_normal(qp.nx), qp.A, qp.B, qp.c, qp.C, qp.D, qp.lo, qp.up,
                      qp.H, [h + 0.01 * rng.standard_normal(len(h)) for h in qp.h])
    x_ref = osqp_exact(*qp2.to_sparse(), eps=1e-12)
    for iters in (10, 20, 50):
        cold = b.solve(qp2, iters)
        warm = b.solve(qp2, iters, prev.w, prev.y)
        assert warm.primal_res < cold.primal_res
        assert warm.dual_res < cold.dual_res
        assert np.abs(warm.w - x_ref).max() < np.abs(cold.w - x_ref).max()


# ---------------------------------------------------------------- sparse patterns

SPARSE_CASES = {
    "uniform": dict(N=10, nx=4, nu=2, m=4, n_eq=1, density=0.15),
    "ragged": dict(N=12, nx=5, nu=[3] * 6 + [2] * 5 + [0], m=[4] * 11 + [0], n_eq=1, density=0.15),
    "zero_stages": dict(N=9, nx=6, nu=[3, 0, 2, 3, 0, 3, 4, 0, 2], m=[5, 0, 3, 0, 6, 4, 0, 5, 2], n_eq=1,
                        density=0.15),
    "diag_hessian": dict(N=8, nx=8, nu=[6, 6, 4, 4, 4, 4, 4, 4], m=10, m_terminal=5, n_eq=3, density=0.15,
                         diagonal_hessian=True),
    "gauss_newton": dict(N=8, nx=6, nu=3, m=5, n_eq=2, strongly_convex=False, density=0.3),
}


def assert_same(ra, rb, tol=1e-9):
    scale = max(1.0, np.abs(ra.y).max(initial=0.0))
    assert np.abs(ra.w - rb.w).max() < tol
    assert np.abs(ra.z - rb.z).max(initial=0.0) < tol
    assert np.abs(ra.y - rb.y).max(initial=0.0) < tol * scale
    assert abs(ra.primal_res - rb.primal_res) < tol
    assert abs(ra.dual_res - rb.dual_res) < tol * scale
    assert abs(ra.dynamics_res - rb.dynamics_res) < 1e-12


def qp_vectors(qp: StagewiseQP):
    lo, up = qp.bounds()
    return qp.x0, np.concatenate(qp.c), np.concatenate(qp.h), lo, up


@pytest.mark.parametrize("case", list(SPARSE_CASES))
@pytest.mark.parametrize("iters", [1, 7, 40])
def test_compiled_equals_numpy_reference_sparse(case, iters):
    rng = np.random.default_rng(20 + iters)
    qp = random_qp(rng, **SPARSE_CASES[case])
    _, vals = qp_patterns(qp)
    assert len(vals[2]) < 0.5 * sum(m * (qp.nx + n) for m, n in zip(qp.m, qp.nu + [0]))   # S is sparse
    w0 = rng.standard_normal(qp.n_w)
    y0 = rng.standard_normal(qp.n_rows)
    a, b = NumpyRiccatiAdmm(rho=0.1, sigma=1e-6, alpha=1.6), CompiledRiccatiAdmm(rho=0.1, sigma=1e-6, alpha=1.6)
    a.factor(qp)
    b.factor(qp)
    ra, rb = a.solve(qp, iters, w0, y0, record=True), b.solve(qp, iters, w0, y0, record=True)
    assert_same(ra, rb)
    for key in ("primal_res", "dual_res", "dynamics_res"):
        assert np.abs(ra.history[key] - rb.history[key]).max() < 1e-9 * max(1.0, np.abs(ra.y).max(initial=0.0))


def test_zero_blocks_and_rows():
    """Whole zero blocks (a B_k, a D_k, rows of S, the inputs' part of H_k) against the reference."""
    rng = np.random.default_rng(8)
    qp = random_qp(rng, N=7, nx=5, nu=3, m=6, n_eq=1, density=0.3)
    qp.B[2][:] = 0.0
    qp.D[3][:] = 0.0
    qp.C[4][1:3] = 0.0
    qp.D[4][1:3] = 0.0                      # two empty stage rows
    qp.C[1][:] = 0.0
    qp.A[5][:, 1] = 0.0                     # a state that does not propagate
    qp.H[6][5:, :] = 0.0
    qp.H[6][:, 5:] = 0.0
    qp.H[6][5:, 5:] = np.eye(3)             # H_uu only, no cross terms
    qp = StagewiseQP(qp.x0, qp.A, qp.B, qp.c, qp.C, qp.D, qp.lo, qp.up, qp.H, qp.h)
    w0, y0 = rng.standard_normal(qp.n_w), rng.standard_normal(qp.n_rows)
    a, b = NumpyRiccatiAdmm(), CompiledRiccatiAdmm()
    a.factor(qp)
    b.factor(qp)
    assert_same(a.solve(qp, 30, w0, y0), b.solve(qp, 30, w0, y0))


def dense_patterns(qp: StagewiseQP):
    """Every entry of every block in the pattern (row-major), values including the zeros."""
    def pat(blocks):
        rows, cols, ptr, vals = [], [], [0], []
        for M in blocks:
            r, c = np.divmod(np.arange(M.size), max(M.shape[1], 1))
            rows.append(r)
            cols.append(c)
            vals.append(M.ravel())
            ptr.append(ptr[-1] + M.size)
        return (np.concatenate(rows), np.concatenate(cols), np.array(ptr)), np.concatenate(vals)
    out = [pat(qp.A), pat(qp.B), pat([qp.stage_matrix(k) for k in range(qp.N + 1)]), pat(qp.H)]
    return [o[0] for o in out], [o[1] for o in out]


@pytest.mark.parametrize("case", ["uniform", "zero_stages", "diag_hessian"])
def test_structural_zeros_give_the_same_result(case):
    """A pattern with entries whose value is 0.0 (here: the dense pattern) equals the nonzero pattern."""
    rng = np.random.default_rng(30)
    qp = random_qp(rng, **SPARSE_CASES[case])
    w0, y0 = rng.standard_normal(qp.n_w), rng.standard_normal(qp.n_rows)
    sparse = CompiledRiccatiAdmm(rho=0.2)
    sparse.factor(qp)
    pats, vals = dense_patterns(qp)
    assert any(np.count_nonzero(v) < len(v) for v in vals)
    dense = PatternRiccatiAdmm(qp.N, qp.nx, qp.nu, qp.m, *pats, rho=0.2)
    lo, up = qp.bounds()
    dense.factor(*vals, lo, up)
    rd = dense.solve(*qp_vectors(qp), w0, y0, 25, record=True)
    assert_same(sparse.solve(qp, 25, w0, y0), rd)
    ref = NumpyRiccatiAdmm(rho=0.2)
    ref.factor(qp)
    assert_same(ref.solve(qp, 25, w0, y0), rd)


def test_pattern_api_and_reuse():
    """PatternRiccatiAdmm on flat values; CompiledRiccatiAdmm reuses the native object while the
    pattern is unchanged and rebuilds it when it changes."""
    rng = np.random.default_rng(40)
    qp = random_qp(rng, **SPARSE_CASES["ragged"])
    pats, vals = qp_patterns(qp)
    lo, up = qp.bounds()
    p = PatternRiccatiAdmm(qp.N, qp.nx, qp.nu, qp.m, *pats, rho=0.3, sigma=1e-5, alpha=1.5)
    assert (p.n_w, p.n_rows) == (qp.n_w, qp.n_rows)
    assert p.nnz == {k: len(v) for k, v in zip("ABSH", vals)}
    p.factor(*vals, lo, up)
    ref = NumpyRiccatiAdmm(rho=0.3, sigma=1e-5, alpha=1.5)
    ref.factor(qp)
    assert_same(ref.solve(qp, 15), p.solve(*qp_vectors(qp), None, None, 15))
    # int32 patterns, non-contiguous value arrays
    p32 = PatternRiccatiAdmm(qp.N, qp.nx, qp.nu, qp.m, *[tuple(a.astype(np.int32) for a in pt) for pt in pats],
                             rho=0.3, sigma=1e-5, alpha=1.5)
    p32.factor(*[np.repeat(v, 2)[::2] for v in vals], lo, up)
    assert_same(ref.solve(qp, 15), p32.solve(*qp_vectors(qp), None, None, 15))

    b = CompiledRiccatiAdmm(rho=0.3, sigma=1e-5, alpha=1.5)
    b.factor(qp)
    first = b._impl
    qp2 = StagewiseQP(qp.x0, [1.01 * a for a in qp.A], qp.B, qp.c, qp.C, qp.D, qp.lo, qp.up, qp.H, qp.h)
    b.factor(qp2)
    assert b._impl is first                      # same pattern: values only
    B3 = [bk.copy() for bk in qp.B]
    B3[0][B3[0] == 0] = 0.5                      # new nonzeros
    qp3 = StagewiseQP(qp.x0, qp.A, B3, qp.c, qp.C, qp.D, qp.lo, qp.up, qp.H, qp.h)
    b.factor(qp3)
    assert b._impl is not first
    ref.factor(qp3)
    assert_same(ref.solve(qp3, 15), b.solve(qp3, 15))


def test_two_objects_in_two_threads_give_the_sequential_results():
    """Two objects solved concurrently from two threads give the sequential results."""
    rng = np.random.default_rng(50)
    qps = [random_qp(rng, **SPARSE_CASES["uniform"]) for _ in range(2)]
    solvers = [CompiledRiccatiAdmm() for _ in qps]
    for s_, qp in zip(solvers, qps):
        s_.factor(qp)
    seq = [s_.solve(qp, 300) for s_, qp in zip(solvers, qps)]
    par = [None, None]

    def run(i):
        solvers[i].factor(qps[i])
        par[i] = solvers[i].solve(qps[i], 300)

    ts = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for a, b in zip(seq, par):
        assert np.array_equal(a.w, b.w) and np.array_equal(a.y, b.y)


def small_pattern():
    """N = 2, nx = 2, nu = [1, 1], m = [1, 1, 1]: valid patterns and values."""
    A = (np.array([0, 1, 0, 1]), np.array([0, 1, 0, 1]), np.array([0, 2, 4]))
    B = (np.array([0, 1]), np.array([0, 0]), np.array([0, 1, 2]))
    S = (np.array([0, 0, 0]), np.array([0, 2, 1]), np.array([0, 2, 3, 3]))
    H = (np.array([0, 1, 2, 0, 1, 2, 0, 1]), np.array([0, 1, 2, 0, 1, 2, 0, 1]), np.array([0, 3, 6, 8]))
    return A, B, S, H


def native(A, B, S, H, N=2, nx=2, nu=(1, 1), m=(1, 1, 0)):
    return wbmpc_native.RiccatiAdmm(N, nx, list(nu), list(m), *A, *B, *S, *H)


def test_small_pattern_is_valid():
    impl = native(*small_pattern())
    assert (impl.n_w, impl.n_rows, impl.nnz_A, impl.nnz_B, impl.nnz_S, impl.nnz_H) == (8, 2, 4, 2, 3, 8)
    impl.factor(np.ones(4), np.ones(2), np.ones(3), np.ones(8), np.ones(2), 1e-6)
    w, y, z, hist, pr, dr, dy = impl.solve(np.zeros(2), np.zeros(4), np.ones(8), -np.ones(2), np.ones(2),
                                           np.zeros(8), np.zeros(2), 5, 1.6, True)
    assert hist.shape == (5, 3) and w.shape == (8,) and y.shape == z.shape == (2,)


@pytest.mark.parametrize("which, change, message", [
    ("A", lambda p: (np.array([0, 0, 0, 1]), np.array([0, 0, 0, 1]), p[2]), "duplicate entry (0, 0)"),
    ("S", lambda p: (np.array([0, 0, 0]), np.array([0, 3, 1]), p[2]), "out of range"),
    ("B", lambda p: (np.array([0, 2]), p[1], p[2]), "entry (2, 0) out of range"),
    ("B", lambda p: (p[0], np.array([0, -1]), p[2]), "out of range"),
    ("A", lambda p: (p[0], p[1], np.array([0, 2])), "A_ptr must have 3 entries"),
    ("A", lambda p: (p[0], p[1], np.array([0, 3, 2])), "non-decreasing"),
    ("A", lambda p: (p[0], p[1], np.array([0, 2, 3])), "must equal len(A_rows)"),
    ("A", lambda p: (p[0][:3], p[1], p[2]), "same length"),
    ("H", lambda p: (np.array([0, 1, 2, 0, 1, 2, 0, 1]), np.array([0, 1, 0, 0, 1, 2, 0, 1]), p[2]),
     "not symmetric"),
    ("H", lambda p: (p[0].astype(float), p[1], p[2]), "int32 or int64"),
])
def test_bad_patterns_raise(which, change, message):
    pats = dict(zip("ABSH", small_pattern()))
    pats[which] = change(pats[which])
    with pytest.raises(ValueError, match=re.escape(message)):
        native(*pats.values())


def test_bad_sizes_and_values_raise():
    with pytest.raises(ValueError, match="len\\(nu\\) must be N"):
        native(*small_pattern(), nu=(1,))
    with pytest.raises(ValueError, match="len\\(m\\) must be N \\+ 1"):
        native(*small_pattern(), m=(1, 1))
    impl = native(*small_pattern())
    ok = [np.ones(4), np.ones(2), np.ones(3), np.ones(8), np.ones(2)]
    with pytest.raises(RuntimeError, match="call factor first"):
        impl.solve(np.zeros(2), np.zeros(4), np.ones(8), -np.ones(2), np.ones(2), np.zeros(8), np.zeros(2), 5, 1.6)
    for i, n in enumerate([5, 1, 4, 7]):
        vals = list(ok)
        vals[i] = np.ones(n)
        with pytest.raises(ValueError, match="value arrays must have the pattern lengths"):
            impl.factor(*vals, 1e-6)
    with pytest.raises(ValueError, match="rho must have n_rows"):
        impl.factor(*ok[:4], np.ones(3), 1e-6)
    with pytest.raises(ValueError, match="rho must be positive"):
        impl.factor(*ok[:4], np.array([1.0, 0.0]), 1e-6)
    with pytest.raises(ValueError, match="sigma"):
        impl.factor(*ok, -1.0)
    bad_h = np.ones(8)
    bad_h[3:6] = [-5.0, 0.0, -5.0]               # H_0 indefinite in u
    with pytest.raises(RuntimeError, match="Quu not positive definite"):
        impl.factor(ok[0], ok[1], ok[2], bad_h, ok[4], 0.0)
    with pytest.raises(RuntimeError, match="call factor first"):  # a failed factor leaves no factorisation
        impl.solve(np.zeros(2), np.zeros(4), np.ones(8), -np.ones(2), np.ones(2), np.zeros(8), np.zeros(2), 5, 1.6)
    impl.factor(*ok, 1e-6)
    args = [np.zeros(2), np.zeros(4), np.ones(8), -np.ones(2), np.ones(2), np.zeros(8), np.zeros(2)]
    for i in range(len(args)):
        bad = list(args)
        bad[i] = np.zeros(len(bad[i]) + 1)
        with pytest.raises(ValueError, match="wrong vector sizes"):
            impl.solve(*bad, 5, 1.6)
    with pytest.raises(ValueError, match="iters"):
        impl.solve(*args, -1, 1.6)
    with pytest.raises(ValueError, match="alpha"):
        impl.solve(*args, 5, 2.5)


# ----------------------------------------------------------------------------- QPs recorded from the planner
@pytest.fixture(scope="module")
def planner_qps():
    from wbmpc.recorded_qps import record_walk

    # a walk started by a step of the command (no ramp of the references): the QPs these thresholds
    # were set on (the ramped start's are others: 1.9e-5 from OSQP's optimum after 20000 iterations)
    qps, pl = record_walk(ticks=6, warmup=10, sets=("planner.nmpc.command_accel=0",
                                                   "planner.nmpc.command_yaw_accel=0"))
    conv = pl.stagewise_map()
    vals = [conv.values(r.Ax, r.q, r.l, r.u, r.dt) for r in qps]
    nc = pl.cfg.nmpc
    return conv, vals, dict(rho=nc.osqp_rho, sigma=nc.osqp_sigma, alpha=nc.osqp_alpha)


def _pattern_solver(conv, settings):
    return PatternRiccatiAdmm(conv.N, conv.nx, conv.nu, conv.m, conv.A_pat, conv.B_pat, conv.S_pat, conv.H_pat,
                              **settings)


def test_planner_qps_compiled_equals_numpy_reference(planner_qps):
    conv, vals, st = planner_qps
    comp, ref = _pattern_solver(conv, st), NumpyRiccatiAdmm(**st)
    yc = yr = None
    for v in vals[:3]:                      # a warm-started sequence, as in the planner
        comp.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        rc = comp.solve(v.x0, v.c, v.h, v.lo, v.up, None, yc, 20)
        qp = conv.to_qp(v)
        ref.factor(qp)
        rr = ref.solve(qp, 20, None, yr)
        yc, yr = rc.y, rr.y
        for a, b in ((rc.w, rr.w), (rc.y, rr.y), (rc.z, rr.z)):
            assert np.abs(a - b).max() <= 1e-9 * max(1.0, np.abs(b).max())
        assert rc.primal_res == pytest.approx(rr.primal_res, rel=1e-8)
        assert rc.dual_res == pytest.approx(rr.dual_res, rel=1e-8)


def test_planner_qp_dynamics_hold_at_every_iterate(planner_qps):
    conv, vals, st = planner_qps
    ric = _pattern_solver(conv, st)
    v = vals[-1]
    ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
    r = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 50, record=True)
    assert len(r.history["dynamics_res"]) == 50
    assert r.history["dynamics_res"].max() <= 1e-11
    assert r.dynamics_res == pytest.approx(conv.to_qp(v).dynamics_residual(r.w), abs=1e-13)


def test_planner_qp_converges_to_osqp_optimum(planner_qps, osqp_exact):
    conv, vals, st = planner_qps
    v = vals[-1]
    x_ref = osqp_exact(*conv.to_sparse(v), eps=1e-11)
    ric = _pattern_solver(conv, st)
    ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
    r = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 20000)
    assert np.abs(r.w - x_ref).max() <= 1e-6
    assert r.primal_res <= 1e-9 and r.dual_res <= 1e-9


def test_planner_qps_warm_start_reduces_residuals(planner_qps):
    conv, vals, st = planner_qps
    ric = _pattern_solver(conv, st)
    y = None
    gains = []
    for v in vals:
        ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        cold = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 20)
        if y is not None:
            warm = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, y, 20)
            gains.append((cold.primal_res / warm.primal_res, cold.dual_res / warm.dual_res))
            y = warm.y
        else:
            y = cold.y
    gains = np.array(gains)
    print("warm-start residual ratios cold / warm (primal, dual):", np.round(gains, 2).tolist())
    assert np.all(gains[:, 0] > 1.5)          # the primal residual drops by more than 1.5x on every QP
    # the dual residual after 20 iterations is barely moved by the warm start on some of these QPs
    # (ratio 1.000 on one of five since the posture reference follows the commanded height): lower
    # on the median QP, and never higher by more than 1 %
    assert np.median(gains[:, 1]) > 1.0 and np.all(gains[:, 1] > 0.99)


def test_planner_qps_single_precision_follows_double(planner_qps):
    """``single``: the x-update's products in float. On a warm-started sequence of planner QPs, 20
    iterations give the double iterates to ~1e-4 relative and the same residuals to 2 %, and the
    dynamics (summed in double) hold to double precision at every iterate."""
    conv, vals, st = planner_qps
    dbl, sgl = _pattern_solver(conv, st), _pattern_solver(conv, dict(st, single=True))
    assert sgl.single and not dbl.single
    yd = ys = None
    for v in vals:
        for s in (dbl, sgl):
            s.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        rd = dbl.solve(v.x0, v.c, v.h, v.lo, v.up, None, yd, 20)
        rs = sgl.solve(v.x0, v.c, v.h, v.lo, v.up, None, ys, 20, record=True)
        yd, ys = rd.y, rs.y
        for a, b in ((rs.w, rd.w), (rs.y, rd.y), (rs.z, rd.z)):
            assert np.abs(a - b).max() <= 1e-3 * np.abs(b).max()
            assert np.abs(a - b).max() > 0.0          # (float is really used)
        assert rs.primal_res == pytest.approx(rd.primal_res, rel=0.02)
        assert rs.dual_res == pytest.approx(rd.dual_res, rel=0.02)
        assert rs.history["dynamics_res"].max() <= 1e-11
        assert rs.dynamics_res == pytest.approx(conv.to_qp(v).dynamics_residual(rs.w), abs=1e-13)


def test_planner_qp_single_precision_reaches_its_float_floor(planner_qps, osqp_exact):
    """In float the iterations stop improving at a floor (the x-update is exact to ~1e-7 relative):
    after 2000 iterations the step is within 1e-2 of the optimum (double: 1e-6 after 20000) and the
    residuals are below 1e-2, far under the 20 iterations' (~1e-2 .. 5e-2 primal)."""
    conv, vals, st = planner_qps
    v = vals[-1]
    x_ref = osqp_exact(*conv.to_sparse(v), eps=1e-11)
    ric = _pattern_solver(conv, dict(st, single=True))
    ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
    r20 = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 20)
    r = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 2000)
    assert np.abs(r.w - x_ref).max() <= 1e-2
    assert r.primal_res <= 1e-2 * max(1.0, r20.primal_res) and r.dual_res <= 1e-2
    assert r.primal_res < r20.primal_res / 10


def test_single_precision_backend_needs_the_compiled_impl():
    from services.planner.nmpc.backends.riccati import RiccatiBackend

    with pytest.raises(WbmpcError, match="single precision needs impl 'compiled'"):
        RiccatiBackend(None, sp.eye(3, format="csc"), None, None, 0.025, 20, 0.1, 1e-6, 1.6, None, None,
                       impl="numpy", single=True)


def test_the_least_squares_dual_residual_vanishes_at_the_optimum_only(planner_qps):
    """``bench qp``'s common-ground dual residual (``_ls_dual``): ~0 at a converged (w, y), not at a
    step 20 iterations in."""
    from wbmpc.bench_qp import _ls_dual

    conv, vals, st = planner_qps
    v = vals[-1]
    ric = _pattern_solver(conv, st)
    ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
    done = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 20000)
    early = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, 20)
    assert _ls_dual(conv, v, done.w, done.y) <= 1e-8
    assert _ls_dual(conv, v, early.w, early.y) > 1e-4
