"""The structure-keeping equilibration of the stagewise QP (services/planner/qp/equilibrate.py), on
QPs recorded from the planner: the same optimum, the same structure, better residuals per iteration."""
import numpy as np
import pytest

from services.planner.qp.admm_riccati import PatternRiccatiAdmm
from services.planner.qp.equilibrate import StagewiseScaling
from services.planner.qp.stagewise import INF
from shared.errors import WbmpcError
from wbmpc.recorded_qps import record_walk


@pytest.fixture(scope="module")
def recorded():
    qps, planner = record_walk(ticks=30, warmup=40)
    conv = planner.stagewise_map()
    vals = [conv.values(r.Ax, r.q, r.l, r.u, r.dt) for r in qps]
    return planner, conv, vals


def _scaling(conv, iters=1):
    return StagewiseScaling(conv, iters=iters)


def test_the_scaled_qp_has_the_original_optimum(recorded, osqp_exact):
    _, conv, vals = recorded
    v = vals[-1]
    sc = _scaling(conv, iters=3)
    sc.compute(v)
    s = sc.scale(v)
    assert not np.allclose(sc.D, 1.0) and not np.allclose(sc.E, 1.0)   # it does scale something
    w = osqp_exact(*conv.to_sparse(v))
    ws = osqp_exact(*conv.to_sparse(s))
    scale = max(1.0, np.abs(w).max())
    assert np.abs(sc.w_out(ws) - w).max() <= 1e-6 * scale
    f, fs = conv.to_qp(v).cost(w), conv.to_qp(s).cost(ws)
    assert abs(fs - sc.c * f) <= 1e-7 * max(1.0, abs(sc.c * f))


def test_the_scaled_qp_is_the_same_problem_in_scaled_variables(recorded):
    """For any w~: the dynamics residuals are D_x^-1 times the original ones at w = D w~, the stage
    rows E S w, the cost c times the original; infinite bounds stay infinite; the dual maps invert."""
    _, conv, vals = recorded
    v = vals[0]
    sc = _scaling(conv)
    sc.compute(v)
    q, qs = conv.to_qp(v), conv.to_qp(sc.scale(v))
    rng = np.random.default_rng(7)
    ws = rng.normal(size=conv.n_w)
    w = sc.w_out(ws)
    o = 0
    xs = [slice(int(conv.woff[k]), int(conv.woff[k]) + conv.nx) for k in range(conv.N + 1)]
    us = [slice(int(conv.woff[k]) + conv.nx, int(conv.woff[k + 1])) for k in range(conv.N)]
    assert np.allclose(qs.x0 * sc.D[xs[0]], q.x0)
    for k in range(conv.N):
        r = w[xs[k + 1]] - q.A[k] @ w[xs[k]] - q.B[k] @ w[us[k]] - q.c[k]
        rs = ws[xs[k + 1]] - qs.A[k] @ ws[xs[k]] - qs.B[k] @ ws[us[k]] - qs.c[k]
        assert np.allclose(rs, r / sc.D[xs[k + 1]], rtol=1e-9, atol=1e-9)
    for k in range(conv.N + 1):
        m = q.C[k].shape[0]
        rows = slice(o, o + m)
        sw = q.C[k] @ w[xs[k]] + (q.D[k] @ w[us[k]] if k < conv.N else 0.0)
        sws = qs.C[k] @ ws[xs[k]] + (qs.D[k] @ ws[us[k]] if k < conv.N else 0.0)
        assert np.allclose(sws, sc.E[rows] * sw, rtol=1e-9, atol=1e-9)
        inf_lo = np.abs(q.lo[k]) >= INF
        assert np.array_equal(qs.lo[k][inf_lo], q.lo[k][inf_lo])
        assert np.allclose(qs.lo[k][~inf_lo], sc.E[rows][~inf_lo] * q.lo[k][~inf_lo])
        o += m
    assert qs.cost(ws) == pytest.approx(sc.c * q.cost(w), rel=1e-9)
    y = rng.normal(size=conv.n_rows)
    assert np.allclose(sc.y_out(sc.y_in(y)), y)


def test_one_ruiz_pass_lowers_the_dual_residual_after_20_iterations(recorded):
    """The reason for it: 20 Riccati-ADMM iterations on the scaled QP, mapped back, leave a lower dual
    residual of the original QP (the planner's warm starts, consecutive QPs) than on the QP as it is,
    once the dual warm start has settled (the first ~25 QPs of a sequence: judged from the 11th on,
    after 50 planner ticks of walking), for a primal violation not much larger."""
    planner, conv, vals = recorded
    nc = planner.cfg.nmpc
    make = lambda: PatternRiccatiAdmm(conv.N, conv.nx, conv.nu, conv.m, conv.A_pat, conv.B_pat, conv.S_pat,
                                      conv.H_pat, rho=nc.osqp_rho, sigma=nc.osqp_sigma, alpha=nc.osqp_alpha)
    plain, scaled, judge = make(), make(), make()
    sc = _scaling(conv)
    y_plain, y_scaled = np.zeros(conv.n_rows), np.zeros(conv.n_rows)
    w0 = np.zeros(conv.n_w)
    dual, viol = {"plain": [], "scaled": []}, {"plain": [], "scaled": []}
    for v in vals:
        plain.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        r = plain.solve(v.x0, v.c, v.h, v.lo, v.up, w0, y_plain, 20)
        y_plain = r.y
        sc.compute(v)
        s = sc.scale(v)
        scaled.factor(s.A, s.B, s.S, s.H, s.lo, s.up)
        ro = sc.result_out(scaled.solve(s.x0, s.c, s.h, s.lo, s.up, w0, sc.y_in(y_scaled), 20))
        y_scaled = ro.y
        tol = 1e-9 * (1.0 + np.abs(ro.z))
        assert np.all(ro.z >= v.lo - tol) and np.all(ro.z <= v.up + tol)   # z back in the original bounds
        judge.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        for name, w, y in (("plain", r.w, r.y), ("scaled", ro.w, y_scaled)):
            j = judge.solve(v.x0, v.c, v.h, v.lo, v.up, w, y, 0)   # residuals of (w, y), no iteration
            assert np.allclose(j.w, w, atol=1e-9)                  # (w is dynamically feasible)
            dual[name].append(j.dual_res)
            viol[name].append(float(np.max(np.maximum(0.0, np.maximum(v.lo - j.z, j.z - v.up)))))
    med = {n: (np.median(dual[n][10:]), np.median(viol[n][10:])) for n in dual}
    assert med["scaled"][0] < 0.5 * med["plain"][0], med
    assert med["scaled"][1] < 1.6 * med["plain"][1], med


def test_zero_passes_is_no_scaling_object(recorded):
    _, conv, _ = recorded
    with pytest.raises(WbmpcError, match=">= 1"):
        _scaling(conv, iters=0)
    with pytest.raises(WbmpcError, match=">= 1"):
        StagewiseScaling(conv, every=0)


def test_a_sequence_recomputes_the_scaling_every_nth_qp_and_after_a_reset(recorded):
    """``scaled``: D, E, c from the 1st, (1 + every)-th, ... QP of a sequence, the QPs between scaled by
    them; ``reset`` starts a new sequence."""
    _, conv, vals = recorded
    seq, one = StagewiseScaling(conv, every=3), StagewiseScaling(conv)
    for i, v in enumerate(vals[:7]):
        s = seq.scaled(v)
        if i % 3 == 0:
            one.compute(v)
        assert np.array_equal(seq.D, one.D) and np.array_equal(seq.E, one.E) and seq.c == one.c
        assert np.array_equal(s.S, one.scale(v).S)
    seq.reset()
    seq.scaled(vals[8])
    one.compute(vals[8])
    assert np.array_equal(seq.D, one.D)


def test_the_planner_walks_with_the_equilibration_on():
    """``planner.nmpc.riccati_scaling: 1`` in closed loop (in process, lockstep): the backend
    equilibrates every QP, and the robot walks forward without falling."""
    from shared.config import load_stack_config
    from shared.messages import VelocityCommand
    from wbmpc.harness import run_inproc
    from wbmpc.summary import heading_velocities
    cfg = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=riccati",
                                  "planner.nmpc.riccati_scaling=1"), mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.4, vy=0.0, wz=0.0, height=cfg.commands.default_height)
    got = {}
    trace = run_inproc(cfg, ((0.0, cmd),), 2.5, on_planner=lambda p: got.setdefault("planner", p))
    nmpc = got["planner"]
    while not hasattr(nmpc, "backend"):              # (the predictive wrapper around the NMPC)
        nmpc = nmpc.planner
    assert nmpc.backend.scaling is not None and nmpc.backend.scaling.iters == 1
    assert not trace.fell
    t, q, v = trace.arrays()
    late = t >= t[-1] - int(0.8e9)
    assert heading_velocities(q[late], v[late])[:, 0].mean() > 0.2
