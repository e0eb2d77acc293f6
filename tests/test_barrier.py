"""The relaxed-barrier penalty on the collision rows (``collision_method: barrier``): the barrier
function, its Gauss-Newton model against finite differences of the NLP's penalty, and the QP with
the penalty's Hessian blocks in both backends and in the stagewise map."""
import numpy as np
import pytest
import scipy.sparse as sp

from services.planner.nmpc.backends.osqp import OsqpBackend
from services.planner.nmpc.backends.riccati import RiccatiBackend
from services.planner.nmpc.barrier import relaxed_log_barrier
from services.planner.nmpc.formulation import NX
from wbmpc.recorded_qps import record_walk

BARRIER = ("planner.nmpc.collision_method=barrier", "planner.nmpc.collision=full")


def test_relaxed_log_barrier_is_minus_log_above_delta_c2_at_delta_and_convex():
    delta = 0.02
    h = np.linspace(-0.1, 0.2, 3001)
    B, dB, d2B = relaxed_log_barrier(h, delta)
    above = h > delta
    np.testing.assert_allclose(B[above], -np.log(h[above]), rtol=1e-12)
    assert np.all(np.isfinite(B)) and np.all(d2B > 0)
    eps = 1e-6
    for x in (-0.05, 0.0, 0.005, delta - 1e-4, delta + 1e-4, 0.1):
        Bp, Bm = relaxed_log_barrier(np.array([x + eps, x - eps]), delta)[0]
        dBp, dBm = relaxed_log_barrier(np.array([x + eps, x - eps]), delta)[1]
        _, d1, d2 = relaxed_log_barrier(np.array([x]), delta)
        assert (Bp - Bm) / (2 * eps) == pytest.approx(d1[0], rel=1e-6)
        assert (dBp - dBm) / (2 * eps) == pytest.approx(d2[0], rel=1e-5)
    below, above_ = relaxed_log_barrier(np.array([delta * (1 - 1e-9)]), delta), relaxed_log_barrier(
        np.array([delta * (1 + 1e-9)]), delta)
    for b, a in zip(below, above_):                     # value, slope and curvature meet at delta
        assert b[0] == pytest.approx(a[0], rel=1e-6)
    with pytest.raises(Exception, match="delta"):
        relaxed_log_barrier(h, 0.0)


@pytest.fixture(scope="module")
def recorded():
    qps, planner = record_walk(ticks=3, warmup=6, vx=0.3, sets=BARRIER)
    return qps, planner


def test_barrier_rows_leave_the_constraints_and_every_qp_carries_the_blocks(recorded):
    qps, planner = recorded
    rows = planner.form.collision_rows
    assert np.all(planner.form.lower[rows] == -np.inf) and np.all(planner.form.upper[rows] == np.inf)
    b = planner.barrier
    n, c = b.q_cols.shape
    assert n == planner.n and c > 0
    for qp in qps:
        assert qp.hess.shape == (n, c, c)
        np.testing.assert_allclose(qp.hess, np.transpose(qp.hess, (0, 2, 1)), atol=1e-12)
        assert np.linalg.eigvalsh(qp.hess).min() >= -1e-9 * max(1.0, np.abs(qp.hess).max())


def test_barrier_gradient_and_hessian_equal_finite_differences_of_the_penalty(recorded):
    _, planner = recorded
    b = planner.barrier
    z = planner.z.copy()
    x_hat = z[:NX].copy()
    G = planner.linearize(z, x_hat)
    grad, hess = b.model(G, planner.vals)
    h = G[b.rows]
    k = int(np.argmin(h.min(axis=1)))                  # the stage nearest to a collision
    cols = b.q_cols[k]
    eps = 1e-6
    g_fd = np.empty(len(cols))
    J_fd = np.empty((b.rows.shape[1], len(cols)))
    for j, col in enumerate(cols):
        zp, zm = z.copy(), z.copy()
        zp[col] += eps
        zm[col] -= eps
        Gp, Gm = planner.constraints(zp, x_hat), planner.constraints(zm, x_hat)
        g_fd[j] = (b.value(Gp) - b.value(Gm)) / (2 * eps)
        J_fd[:, j] = (Gp[b.rows[k]] - Gm[b.rows[k]]) / (2 * eps)
    scale = max(1e-3, np.abs(g_fd).max())
    assert np.abs(grad[k] - g_fd).max() <= 1e-5 * scale
    _, _, d2B = relaxed_log_barrier(h[k], b.delta)
    H_gn = b.mu * J_fd.T @ (d2B[:, None] * J_fd)       # Gauss-Newton: mu J^T diag(B'') J
    assert np.abs(hess[k] - H_gn).max() <= 1e-5 * max(1e-3, np.abs(H_gn).max())
    # every other stage's gradient too (a cheaper check: the chain rule on A's own rows)
    _, dB, _ = relaxed_log_barrier(h, b.delta)
    A = planner.A.tocsr()
    for kk in range(planner.n):
        Jk = A[b.rows[kk]][:, b.q_cols[kk]].toarray()
        np.testing.assert_allclose(grad[kk], b.mu * dB[kk] @ Jk, rtol=1e-10, atol=1e-12)


def _blocks(planner, hess) -> sp.csc_matrix:
    """The penalty's Hessian blocks as a z-space matrix."""
    cols = planner.barrier.q_cols
    r = np.repeat(cols, cols.shape[1], axis=1).reshape(-1)
    c = np.tile(cols, (1, cols.shape[1])).reshape(-1)
    return sp.csc_matrix((hess.reshape(-1), (r, c)), shape=planner.form.cost.P.shape)


def test_osqp_with_the_blocks_equals_osqp_built_on_the_assembled_hessian(recorded):
    qps, planner = recorded
    nc = planner.cfg.nmpc
    D, E = planner.backend.D, planner.backend.E
    rec = qps[-1]
    common = (planner.A.copy(), planner.form.lower, planner.form.upper, nc.admm_iters, nc.osqp_rho,
              nc.osqp_sigma, nc.osqp_alpha, D, E, nc.osqp_scaling)
    with_blocks = OsqpBackend(planner.form.cost.P, *common, hess_cols=planner.barrier.q_cols)
    P_total = (planner.form.cost.P + _blocks(planner, rec.hess)).tocsc()
    assembled = OsqpBackend(P_total, *common)
    d1, r1 = with_blocks.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt, hess=rec.hess)
    d2, r2 = assembled.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    assert r1.iterations == r2.iterations == nc.admm_iters
    assert np.all(np.isfinite(d1))
    np.testing.assert_allclose(d1, d2, rtol=1e-6, atol=1e-8 * max(1.0, np.abs(d2).max()))
    # and the blocks matter: without them the step differs
    d0, _ = OsqpBackend(planner.form.cost.P, *common).solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    assert np.abs(d0 - d2).max() > 1e-6 * max(1.0, np.abs(d2).max())


def test_stagewise_map_with_the_blocks_keeps_the_cost_and_the_optimum(recorded, osqp_exact):
    qps, planner = recorded
    D, E = planner.qp_scale
    conv = planner.stagewise_map(hess_cols=planner.barrier.q_cols)
    rng = np.random.default_rng(7)
    rec = qps[-1]
    v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt, hess=rec.hess)
    qp = conv.to_qp(v)
    P_total = (planner.form.cost.P + _blocks(planner, rec.hess)).tocsc()
    for _ in range(3):                                  # the cost of any step is the same in both forms
        d = rng.normal(size=planner.lay.n_z)
        w = conv.from_z(d, rec.dt)
        assert qp.cost(w) == pytest.approx(0.5 * d @ (P_total @ d) + rec.q @ d, rel=1e-10)
    # and so is the optimum
    A = planner.A.copy()
    A.data = rec.Ax.copy()
    Ds = sp.diags(D)
    d_paper = D * osqp_exact((Ds @ P_total @ Ds).tocsc(), D * rec.q, (sp.diags(E) @ A @ Ds).tocsc(), E * rec.l,
                             E * rec.u)
    d_st = conv.to_z(osqp_exact(*conv.to_sparse(v)))
    assert np.abs(d_st - d_paper).max() <= 1e-6 * max(1.0, np.abs(d_paper).max())


def test_compiled_riccati_with_the_blocks_equals_the_numpy_reference(recorded):
    qps, planner = recorded
    nc = planner.cfg.nmpc
    D, E = planner.backend.D, planner.backend.E
    args = (planner.lay, planner.form.cost.P, planner.A, planner.form.box_columns, planner.dt, nc.admm_iters,
            nc.osqp_rho, nc.osqp_sigma, nc.osqp_alpha, D, E)
    comp = RiccatiBackend(*args, impl="compiled", hess_cols=planner.barrier.q_cols)
    ref = RiccatiBackend(*args, impl="numpy", hess_cols=planner.barrier.q_cols)
    for rec in qps:
        ref.y = comp.y.copy()
        d_ref, _ = ref.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt, hess=rec.hess)
        d, _ = comp.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt, hess=rec.hess)
        assert np.all(np.isfinite(d))
        assert np.abs(d - d_ref).max() <= 1e-9 * max(1.0, np.abs(d_ref).max())
