"""ADMM with a Riccati x-update (services/planner/qp): NumPy reference, compiled backend, OSQP."""
from __future__ import annotations

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from services.planner.qp.admm_riccati import (RHO_EQ_OVER_RHO_INEQ, RHO_MIN, CompiledRiccatiAdmm,
                                              NumpyRiccatiAdmm, rho_vector)
from services.planner.qp.stagewise import StagewiseQP, random_qp

pytest.importorskip("wbmpc_native", reason="native/ not built (make venv builds it)")

CASES = {
    "uniform": dict(N=10, nx=4, nu=2, m=4, n_eq=1),
    "ragged": dict(N=12, nx=5, nu=[3] * 6 + [2] * 5 + [0], m=[4] * 11 + [0], n_eq=1),
    "gauss_newton": dict(N=8, nx=6, nu=3, m=5, n_eq=2, strongly_convex=False),
    "no_rows": dict(N=6, nx=3, nu=2, m=0, m_terminal=0, n_eq=0),
}


def osqp_optimum(qp: StagewiseQP) -> np.ndarray:
    P, q, A, l, u = qp.to_sparse()
    prob = osqp.OSQP()
    prob.setup(P=sp.triu(P, format="csc"), q=q, A=A, l=l, u=u, eps_abs=1e-12, eps_rel=1e-12,
               max_iter=200000, polishing=True, verbose=False)
    res = prob.solve(raise_error=False)
    assert res.info.status == "solved"
    return np.asarray(res.x)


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
def test_converges_to_osqp_optimum(case, seed):
    qp = random_qp(np.random.default_rng(seed), **CASES[case])
    x_ref = osqp_optimum(qp)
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


def test_warm_start_reduces_residuals():
    """The next QP (perturbed x0, h) from the previous solution beats a cold start at equal iterations."""
    rng = np.random.default_rng(5)
    qp = random_qp(rng, N=15, nx=6, nu=3, m=5, n_eq=1)
    b = CompiledRiccatiAdmm(rho=0.5)
    b.factor(qp)
    prev = b.solve(qp, 400)
    qp2 = StagewiseQP(qp.x0 + 0.01 * rng.standard_normal(qp.nx), qp.A, qp.B, qp.c, qp.C, qp.D, qp.lo, qp.up,
                      qp.H, [h + 0.01 * rng.standard_normal(len(h)) for h in qp.h])
    x_ref = osqp_optimum(qp2)
    for iters in (10, 20, 50):
        cold = b.solve(qp2, iters)
        warm = b.solve(qp2, iters, prev.w, prev.y)
        assert warm.primal_res < cold.primal_res
        assert warm.dual_res < cold.dual_res
        assert np.abs(warm.w - x_ref).max() < np.abs(cold.w - x_ref).max()
