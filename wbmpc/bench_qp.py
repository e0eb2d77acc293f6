"""`wbmpc bench qp`: Riccati-ADMM (compiled) against OSQP on the same QPs recorded from the planner.

For each horizon (N 32 at dt 25 ms, N 16 at dt 50 ms) the planner walks in process (closed loop,
v_x 0.5 m/s, OSQP backend) and the QPs (13) of ``--ticks`` consecutive ticks are recorded. Then, in
this one process, on the same sequence, for 20 and 200 iterations (``--admm-iters``):

- ``riccati``: the stagewise QP (``nmpc.stagewise_map``) by ADMM with the Riccati x-update (C++);
- ``riccati_scaled``: the same after one Ruiz pass of the structure-keeping equilibration
  (``qp.equilibrate``, ``planner.nmpc.riccati_scaling: 1``), the QPs a sequence for it as in the
  planner, its step and duals mapped back; the equilibration's time is in its ``assembly``;
- ``osqp``: OSQP on exactly that stagewise QP (identical data: the same scaled variables, the
  dynamics and x_0 as equality rows), value updates of a fixed sparsity;
- ``osqp_paper``: OSQP on the paper's form of the same QP, as the planner's OSQP path solves it.

All of them with the planner's settings (rho, sigma, alpha, no termination check, OSQP's Ruiz
``scaling`` iterations), warm-started in the dual from their previous QP and in the primal from the
zero step, as in the planner. Times per QP: ``factor`` (OSQP ``update``: new values, equilibration
and refactorisation; Riccati: the backward pass on matrices, plus, reported separately and included
in ``total``, the assembly of the stagewise values from the paper's), ``iter`` (the fixed
iterations divided by their number) and ``total`` (the whole QP step); medians and p90 over the
sequence. Residuals: OSQP's own primal and dual residual of its problem, the Riccati rows' those
of the original stagewise QP at the step and duals they return, and on common ground the violation of the stagewise QP (dynamics and stage rows, scaled units) by the returned step.

The two dual residuals are not the same measure: OSQP's uses its own multipliers of the dynamics
rows (iterates of its ADMM), the Riccati rows' the costates that the backward recursion gives (the
gradient in the states zeroed, what is left in the inputs). ``dual (LS)`` puts OSQP on the identical
stagewise QP and the Riccati rows on one ground: || H w + h + S^T y + G^T lam ||_inf at the returned
(w, y) of the stage rows, with lam the dynamics multipliers that fit best in least squares (G: the
dynamics and x_0 rows); the same function of (w, y) for every backend (not for ``osqp_paper``, whose
multipliers are of the paper's rows).

The Riccati rows run in the planner's ``riccati_precision`` unless ``precision`` is given.

Residuals can mislead on their own (a setting that lowers one of them can leave the step further from
the solution), so with ``exact`` every recorded QP is also solved to convergence (the Riccati-ADMM in
double, ``EXACT_ITERS`` iterations from a cold start, a few seconds per horizon per 10 QPs) and each
backend's step is compared with that solution: ``step error`` = |w - w*|_inf / max(1, |w*|_inf) in the
stagewise QP's (scaled) variables, the same for every backend, ``osqp_paper``'s step mapped there.
How converged the references are is reported (``exact_reference``: their residuals' median and max).
"""
from __future__ import annotations

import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from services.planner.nmpc.backends.osqp import OsqpBackend
from services.planner.qp.admm_riccati import PatternRiccatiAdmm
from services.planner.qp.equilibrate import StagewiseScaling
from shared.errors import WbmpcError
from wbmpc.recorded_qps import record_walk

CASES = (("N32", 0.025), ("N16", 0.05))
EXACT_ITERS = 20000      #: iterations of the reference solves (``exact``)
BACKENDS = ("osqp", "riccati", "riccati_scaled", "osqp_paper")


def _stats(x) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def _violation(qp, w: np.ndarray) -> float:
    s = qp.constraint_values(w)
    lo, up = qp.bounds()
    return max(float(np.maximum(0.0, np.maximum(lo - s, s - up)).max(initial=0.0)), qp.dynamics_residual(w))


def _ls_dual(conv, v, w: np.ndarray, y: np.ndarray) -> float:
    """|| H w + h + S^T y + G^T lam ||_inf with the least-squares dynamics multipliers lam (G: the
    x_0 and dynamics rows of ``conv.to_sparse``), at (w, y) of the stagewise QP ``v``."""
    P, q, A, _, _ = conv.to_sparse(v)
    r0 = conv.nx * (conv.N + 1)
    G, S = A[:r0], A[r0:]
    g = P @ w + q + S.T @ y
    lam = spla.spsolve((G @ G.T).tocsc(), -(G @ g))
    return float(np.abs(g + G.T @ lam).max())


def _riccati_rows(qps, conv, ric, sc, judge, dense, iters: int) -> dict:
    """Riccati-ADMM ``ric`` on the QP sequence ``qps``, equilibrated by ``sc`` if given (its step and
    duals mapped back; the equilibration's time is in the assembly), warm-started in the dual as in the
    planner; the residuals of the original QP at the returned (w, y, z), by ``judge``."""
    o = {k: [] for k in ("assembly_ms", "factor_ms", "iter_ms", "total_ms", "primal_res", "dual_res",
                         "dual_res_ls", "violation", "w")}
    y = np.zeros(conv.n_rows)
    w0 = np.zeros(conv.n_w)
    steps = []
    for rec in qps:                        # only the QP step itself in this loop, as in the planner
        t0 = time.perf_counter()
        v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
        if sc is not None:
            v = sc.scaled(v)
        t1 = time.perf_counter()
        ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        t2 = time.perf_counter()
        r = ric.solve(v.x0, v.c, v.h, v.lo, v.up, w0, y if sc is None else sc.y_in(y), iters)
        t3 = time.perf_counter()
        if sc is not None:
            r = sc.result_out(r)
        y = r.y
        steps.append((r.w, y, r.z))
        o["assembly_ms"].append((t1 - t0) * 1e3)
        o["factor_ms"].append((t2 - t1) * 1e3)
        o["iter_ms"].append((t3 - t2) * 1e3 / iters)
        o["total_ms"].append((t3 - t0) * 1e3)
    for (w, yy, z), (v, qp) in zip(steps, dense):
        judge.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        j = judge.solve(v.x0, v.c, v.h, v.lo, v.up, w, yy, 0)         # at (w, y): S w and the dual residual
        o["primal_res"].append(float(np.max(np.abs(j.z - z), initial=0.0)))
        o["dual_res"].append(j.dual_res)
        o["dual_res_ls"].append(_ls_dual(conv, v, w, yy))
        o["violation"].append(_violation(qp, w))
        o["w"].append(w)
    return o


def _riccati(conv, nc, single: bool = False) -> PatternRiccatiAdmm:
    """A Riccati-ADMM on the stagewise map ``conv`` with the planner's ADMM settings ``nc``."""
    return PatternRiccatiAdmm(conv.N, conv.nx, conv.nu, conv.m, conv.A_pat, conv.B_pat, conv.S_pat, conv.H_pat,
                              rho=nc.osqp_rho, sigma=nc.osqp_sigma, alpha=nc.osqp_alpha, single=single)


def _exact_solutions(qps, planner) -> tuple[list[np.ndarray], dict]:
    """The converged step of every QP (double, EXACT_ITERS iterations, cold) and how converged."""
    nc = planner.cfg.nmpc
    conv = planner.stagewise_map()
    ric = _riccati(conv, nc)
    ws, pr, dr = [], [], []
    for rec in qps:
        v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
        ric.factor(v.A, v.B, v.S, v.H, v.lo, v.up)
        r = ric.solve(v.x0, v.c, v.h, v.lo, v.up, None, None, EXACT_ITERS)
        ws.append(r.w)
        pr.append(r.primal_res)
        dr.append(r.dual_res)
    info = {"iterations": EXACT_ITERS, "primal_res": {"median": float(np.median(pr)), "max": float(np.max(pr))},
            "dual_res": {"median": float(np.median(dr)), "max": float(np.max(dr))}}
    return ws, info


def _step_error(w: np.ndarray, w_ref: np.ndarray) -> float:
    return float(np.abs(w - w_ref).max() / max(1.0, np.abs(w_ref).max())) if np.all(np.isfinite(w)) else np.inf


def _run_case(qps, planner, iters: int, single: bool, exact: list[np.ndarray] | None = None) -> dict:
    nc = planner.cfg.nmpc
    D, E = planner.qp_scale
    conv = planner.stagewise_map()
    rows = {b: {"factor_ms": [], "iter_ms": [], "total_ms": [], "primal_res": [], "dual_res": [],
                "dual_res_ls": [], "violation": [], "step_error": []} for b in BACKENDS}
    dense = []                             # the same QPs, for OSQP and the residuals (not timed)
    for rec in qps:
        v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
        dense.append((v, conv.to_qp(v)))
    judge = _riccati(conv, nc)             # the original QP's residuals at a step (no iteration)
    for name, sc in (("riccati", None), ("riccati_scaled", StagewiseScaling(conv, iters=1))):
        rows[name].update(_riccati_rows(qps, conv, _riccati(conv, nc, single), sc, judge, dense, iters))
        rows[name]["step_error"] = ([_step_error(w, wr) for w, wr in zip(rows[name].pop("w"), exact)]
                                    if exact is not None else [np.nan] * len(qps))
    # OSQP, with the planner's OSQP settings (``OsqpBackend``), on the identical stagewise QPs (already
    # scaled: unit D, E) and on the paper's form (the planner's OSQP path)
    P, _, A, l, u = conv.to_sparse(dense[0][0])
    sparse = [conv.to_sparse(v) for v, _ in dense]
    backends = {
        "osqp": (OsqpBackend(P, A, l, u, iters, nc.osqp_rho, nc.osqp_sigma, nc.osqp_alpha, np.ones(A.shape[1]),
                             np.ones(A.shape[0]), nc.osqp_scaling),
                 [(Ak.data, q, lk, uk) for _, q, Ak, lk, uk in sparse], lambda x, rec: x),
        "osqp_paper": (OsqpBackend(planner.form.cost.P, planner.A, planner.form.lower, planner.form.upper, iters,
                                   nc.osqp_rho, nc.osqp_sigma, nc.osqp_alpha, D, E, nc.osqp_scaling),
                       [(rec.Ax, rec.q, rec.l, rec.u) for rec in qps], lambda d, rec: conv.from_z(d, rec.dt)),
    }
    for name, (be, data, to_w) in backends.items():
        o = rows[name]
        steps = []
        for args in data:
            t0 = time.perf_counter()
            x, res = be.solve(*args)
            t1 = time.perf_counter()
            o["factor_ms"].append(res.update_ms)
            o["iter_ms"].append(res.solve_ms / iters)
            o["total_ms"].append((t1 - t0) * 1e3)
            o["primal_res"].append(res.primal_res)
            o["dual_res"].append(res.dual_res)
            steps.append((x, be.y.copy()))
        r0 = conv.nx * (conv.N + 1)
        for (x, yb), rec, (v, qp) in zip(steps, qps, dense):
            ok = np.all(np.isfinite(x))
            o["violation"].append(_violation(qp, to_w(x, rec)) if ok else np.inf)
            o["dual_res_ls"].append(_ls_dual(conv, v, x, yb[r0:]) if ok and name == "osqp" else np.nan)
        o["step_error"] = ([_step_error(to_w(x, rec), wr) for (x, _), rec, wr in zip(steps, qps, exact)]
                           if exact is not None else [np.nan] * len(qps))
    skip = 1 if len(qps) > 1 else 0           # the first QP pays one-off allocations
    out = {}
    for b, d in rows.items():
        out[b] = {k: _stats(x[skip:]) for k, x in d.items() if k.endswith("_ms")}
        for k in ("primal_res", "dual_res", "dual_res_ls", "violation", "step_error"):
            x = np.asarray(d[k][skip:], dtype=float)
            none = np.all(np.isnan(x))          # not computed: dual_res_ls of osqp_paper, step_error without exact
            out[b][k] = None if none else float(np.median(x))
            out[b][k + "_p90"] = None if none else float(np.percentile(x, 90))
    out["size"] = {"stagewise_variables": conv.n_w, "stagewise_stage_rows": conv.n_rows,
                   "osqp_stagewise_rows": int(A.shape[0]), "osqp_stagewise_nnz": int(A.nnz + sp.triu(P).nnz),
                   "paper_variables": planner.lay.n_z, "paper_rows": planner.lay.n_rows,
                   "riccati_nnz": {"A": len(dense[0][0].A), "B": len(dense[0][0].B), "S": len(dense[0][0].S),
                                   "H": len(dense[0][0].H)}}
    return out


def bench_qp(ticks: int = 60, warmup: int = 20, iters: tuple[int, ...] = (20, 200), vx: float = 0.5,
             cases: tuple[str, ...] = ("N32", "N16"), precision: str | None = None, exact: bool = False) -> dict:
    """{backend: {case: figures}} for case in N32_K20, N32_K200, N16_K20, N16_K200, plus sizes."""
    result: dict = {b: {} for b in BACKENDS}
    result["size"] = {}
    result["ticks"] = ticks
    for name, dt in CASES:
        if name not in cases:
            continue
        print(f"bench qp: recording {ticks} planner QPs at dt {dt} s ({name}) ...", file=sys.stderr, flush=True)
        qps, planner = record_walk(dt=dt, ticks=ticks, warmup=warmup, vx=vx)
        if len(qps) < ticks:
            raise WbmpcError(f"bench qp: only {len(qps)} of {ticks} QPs recorded at dt {dt} s (the walk fell?)")
        ref = None
        if exact:
            print(f"bench qp: {name}, solving the {len(qps)} QPs to convergence ({EXACT_ITERS} iterations each) ...",
                  file=sys.stderr, flush=True)
            ref, info = _exact_solutions(qps, planner)
            result.setdefault("exact_reference", {})[name] = info
        for k in iters:
            print(f"bench qp: {name}, {k} iterations, {len(qps)} QPs per backend ...", file=sys.stderr, flush=True)
            prec = precision or planner.cfg.nmpc.riccati_precision
            result["riccati_precision"] = prec
            r = _run_case(qps, planner, k, prec == "single", ref)
            result["size"][name] = r.pop("size")
            for b in BACKENDS:
                result[b][f"{name}_K{k}"] = r[b]
    return result


def print_qp_table(r: dict) -> None:
    for name, s in r["size"].items():
        print(f"{name}: paper form {s['paper_variables']} variables, {s['paper_rows']} rows; stagewise "
              f"{s['stagewise_variables']} variables, {s['stagewise_stage_rows']} stage rows (OSQP form "
              f"{s['osqp_stagewise_rows']} rows, {s['osqp_stagewise_nnz']} nonzeros); Riccati nonzeros {s['riccati_nnz']}")
    for name, e in r.get("exact_reference", {}).items():
        print(f"{name}: step errors against each QP solved by {e['iterations']} iterations (double), whose residuals "
              f"are primal median {e['primal_res']['median']:.1e} (max {e['primal_res']['max']:.1e}), dual median "
              f"{e['dual_res']['median']:.1e} (max {e['dual_res']['max']:.1e})")
    print(f"{'case':>9} {'backend':>14} {'factor med':>11} {'p90':>7} {'iter med':>9} {'total med':>10} "
          f"{'p90':>7} {'prim res':>9} {'dual res':>9} {'dual (LS)':>9} {'violation':>10}   "
          f"{'step err':>9}   [ms; {r['ticks']} recorded QPs; Riccati x-update in {r['riccati_precision']}]")
    cases = list(r["riccati"].keys())
    for c in cases:
        for b in BACKENDS:
            d = r[b][c]
            extra = f"   (assembly {d['assembly_ms']['median']:.3f})" if "assembly_ms" in d else ""
            print(f"{c:>9} {b:>14} {d['factor_ms']['median']:11.3f} {d['factor_ms']['p90']:7.3f} "
                  f"{d['iter_ms']['median']:9.4f} {d['total_ms']['median']:10.3f} {d['total_ms']['p90']:7.3f} "
                  f"{d['primal_res']:9.1e} {d['dual_res']:9.1e} "
                  f"{'-' if d['dual_res_ls'] is None else format(d['dual_res_ls'], '9.1e'):>9} {d['violation']:10.1e} "
                  f"{'-' if d['step_error'] is None else format(d['step_error'], '9.2e'):>9}{extra}")
        o, ri = r["osqp"][c]["total_ms"]["median"], r["riccati"][c]["total_ms"]["median"]
        op = r["osqp_paper"][c]["total_ms"]["median"]
        rs = r["riccati_scaled"][c]["total_ms"]["median"]
        print(f"{c:>9} {'':>14} total ratio osqp / riccati {o / ri:.2f}, osqp_paper / riccati {op / ri:.2f}, "
              f"osqp / riccati_scaled {o / rs:.2f}")
