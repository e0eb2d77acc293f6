"""The NMPC's QP in stagewise form: the same QP as the paper's, on QPs recorded from the planner."""
import numpy as np
import pytest
import scipy.sparse as sp

from shared.errors import FormulationError
from wbmpc.recorded_qps import record_walk


@pytest.fixture(scope="module")
def recorded():
    qps, planner = record_walk(ticks=6, warmup=10)
    conv = planner.stagewise_map()
    return qps, planner, conv


def _paper_qp(planner, rec):
    """The planner's QP (13) over d, in the OSQP path's scaling (d = D d~)."""
    A = planner.A.copy()
    A.data = rec.Ax.copy()
    D, E = planner.backend.D, planner.backend.E
    Ds = sp.diags(D)
    P = planner.form.cost.P
    return (Ds @ P @ Ds).tocsc(), D * rec.q, (sp.diags(E) @ A @ Ds).tocsc(), E * rec.l, E * rec.u, D


def test_sizes_and_structure(recorded):
    qps, planner, conv = recorded
    N = planner.n
    assert conv.N == N == 32
    assert conv.nu == [24 + 12 + 18] * 2 + [24 + 12] * (N - 2)
    # every non-dynamics, non-initial row of the paper's QP is one stage row
    paper_rows = planner.lay.n_rows - 48 - 24 * N
    assert conv.n_rows == paper_rows
    assert sorted(conv.row_src) == sorted(set(range(planner.lay.n_rows)) - set(range(48)) - set(conv.dyn_rows))
    for rec in qps:
        conv.check(rec.Ax)          # the integration rows are explicit in q_k+1


def test_stagewise_optimum_equals_the_paper_qp_optimum(recorded, osqp_exact):
    qps, planner, conv = recorded
    rec = qps[-1]
    P, q, A, l, u, D = _paper_qp(planner, rec)
    d_paper = D * osqp_exact(P, q, A, l, u)
    v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    w = osqp_exact(*conv.to_sparse(v))
    d_st = conv.to_z(w)
    scale = max(1.0, np.abs(d_paper).max())
    assert np.abs(d_st - d_paper).max() <= 1e-6 * scale
    Pz = planner.form.cost.P
    f_paper = 0.5 * d_paper @ (Pz @ d_paper) + rec.q @ d_paper
    assert abs(conv.to_qp(v).cost(w) - f_paper) <= 1e-7 * max(1.0, abs(f_paper))


def test_the_map_between_the_forms_keeps_feasibility_and_cost(recorded, osqp_exact):
    qps, planner, conv = recorded
    rng = np.random.default_rng(3)
    for rec in qps[:3]:
        v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
        qp = conv.to_qp(v)
        # the paper QP's optimum, a feasible point of (13), maps to a feasible point of the stagewise QP
        P, q, A, l, u, D = _paper_qp(planner, rec)
        d = D * osqp_exact(P, q, A, l, u)
        w = conv.from_z(d, rec.dt)
        assert qp.dynamics_residual(w) <= 1e-9
        s = qp.constraint_values(w)
        lo, up = qp.bounds()
        assert np.maximum(0.0, np.maximum(lo - s, s - up)).max() <= 1e-7
        np.testing.assert_allclose(conv.to_z(w), d, atol=1e-12)
        # any d: the stagewise rows of from_z(d) equal the paper rows of d (scaled)
        d = rng.normal(size=planner.lay.n_z)
        w = conv.from_z(d, rec.dt)
        A = planner.A.copy()
        A.data = rec.Ax
        Ad = conv.E * (A @ d)
        np.testing.assert_allclose(qp.constraint_values(w), Ad[conv.row_src], rtol=1e-9, atol=1e-9)
        Pz = planner.form.cost.P
        assert qp.cost(w) == pytest.approx(0.5 * d @ (Pz @ d) + rec.q @ d, rel=1e-10)


def test_fixed_sparsity_form_equals_the_dense_form(recorded):
    qps, _, conv = recorded
    rec = qps[0]
    v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    P1, q1, A1, l1, u1 = conv.to_sparse(v)
    P2, q2, A2, l2, u2 = conv.to_qp(v).to_sparse()
    assert abs(P1 - P2).max() == 0 and abs(A1 - A2).max() == 0
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(l1, l2)
    np.testing.assert_array_equal(u1, u2)
    v2 = conv.values(qps[1].Ax, qps[1].q, qps[1].l, qps[1].u, qps[1].dt)
    A3 = conv.to_sparse(v2)[2]
    np.testing.assert_array_equal(A3.indices, A1.indices)      # same pattern, new values
    np.testing.assert_array_equal(A3.indptr, A1.indptr)


def test_q_next_coefficient_must_be_one(recorded):
    qps, _, conv = recorded
    Ax = qps[0].Ax.copy()
    Ax[conv.q1_nonzeros[5]] = 0.5
    with pytest.raises(FormulationError, match="not 1"):
        conv.check(Ax)


def test_compiled_scatter_equals_numpy(recorded):
    qps, _, conv = recorded
    assert conv.native, "wbmpc_native is built by the set-up step"
    for rec in qps[:2]:
        a = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt, native=True)
        b = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt, native=False)
        for name in ("A", "B", "S", "H", "x0", "c", "h", "lo", "up"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-14, atol=1e-14)
