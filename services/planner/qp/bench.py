"""`wbmpc bench qp`: Riccati-ADMM (compiled) against OSQP on the same stagewise QPs, same process.

A sequence of random stagewise QPs of NMPC size (default N 32, nx 48 = (q, v), nu 36 = (a, F) and
54 on the two torque stages, stage rows ~ the NMPC's non-dynamics rows per knot) with a fixed
sparsity: consecutive QPs perturb the values of A, B, C, D (the Hessian is constant, as the NMPC's
Gauss-Newton P), x0 and h, as consecutive SQP ticks do. Both backends run the same fixed number
of ADMM iterations with the same rho, sigma, alpha and are warm-started (primal and dual) from their
previous solution. OSQP gets the QP as a sparse QP (dynamics and x_0 as equality rows) with the
NMPC backend's settings (no termination check, Ruiz ``scaling`` iterations at every update).

Times: "factorisation" = OSQP ``update`` (new A values, refactorisation, Ruiz scaling) vs the
Riccati backward pass on matrices; "ADMM" = the fixed iterations (OSQP ``solve``; Riccati ``solve``
including its warm-start roll-out and final residuals); medians and p90 over the sequence. Residuals
on the common ground: the dynamics residual and the stage-row violation max(lo - S w, S w - up, 0)
of the returned iterate, plus each solver's own primal / dual residual.
"""
from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from services.planner.qp.admm_riccati import CompiledRiccatiAdmm
from services.planner.qp.stagewise import StagewiseQP, random_qp


def _perturbed(qp: StagewiseQP, rng: np.random.Generator, eps: float) -> StagewiseQP:
    def pm(M):
        return M * (1.0 + eps * rng.standard_normal(M.shape))

    return StagewiseQP(qp.x0 + eps * rng.standard_normal(qp.nx), [pm(a) for a in qp.A], [pm(b) for b in qp.B],
                       qp.c, [pm(c) for c in qp.C], [pm(d) for d in qp.D], qp.lo, qp.up, qp.H,
                       [h + eps * rng.standard_normal(len(h)) for h in qp.h])


def _violation(qp: StagewiseQP, w: np.ndarray) -> float:
    s = qp.constraint_values(w)
    lo, up = qp.bounds()
    return float(np.maximum(0.0, np.maximum(lo - s, s - up)).max(initial=0.0))


def _stats(x) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def bench_qp(n: int = 32, nx: int = 48, nu: int = 36, nu_tau: int = 18, n_tau: int = 2, m: int = 84,
             n_eq: int = 20, density: float = 0.15, iters: int = 20, n_qps: int = 30, rho: float = 0.1,
             sigma: float = 1e-6, alpha: float = 1.6, scaling: int = 1, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    nus = [nu + (nu_tau if k < n_tau else 0) for k in range(n)]
    base = random_qp(rng, N=n, nx=nx, nu=nus, m=m, m_terminal=m // 2, n_eq=n_eq, density=density,
                     diagonal_hessian=True)
    qps = [base] + [_perturbed(base, rng, 0.02) for _ in range(n_qps - 1)]
    P, q, A, l, u = base.to_sparse()
    A = A.tocsc()
    A.sort_indices()
    pattern = A.copy()
    prob = osqp.OSQP()
    prob.setup(P=sp.triu(P, format="csc"), q=q, A=A, l=l, u=u, max_iter=iters, check_termination=0,
               warm_starting=True, polishing=False, adaptive_rho=False, rho=rho, sigma=sigma, alpha=alpha,
               scaling=scaling, verbose=False, eps_abs=1e-6, eps_rel=1e-6, eps_prim_inf=1e-30, eps_dual_inf=1e-30)
    ric = CompiledRiccatiAdmm(rho=rho, sigma=sigma, alpha=alpha)
    out = {name: {"factor_ms": [], "admm_ms": [], "dynamics_res": [], "violation": [], "primal_res": [],
                  "dual_res": []} for name in ("osqp", "riccati")}
    xo, yo = np.zeros(base.n_w), np.zeros(A.shape[0])
    wr, yr = None, None
    for qp in qps:
        _, qk, Ak, lk, uk = qp.to_sparse()
        Ak = Ak.tocsc()
        Ak.sort_indices()
        assert np.array_equal(Ak.indices, pattern.indices) and np.array_equal(Ak.indptr, pattern.indptr)
        # OSQP
        t0 = time.perf_counter()
        prob.update(Ax=Ak.data, q=qk, l=lk, u=uk)
        t1 = time.perf_counter()
        prob.warm_start(x=xo, y=yo)
        res = prob.solve(raise_error=False)
        t2 = time.perf_counter()
        xo, yo = np.asarray(res.x, dtype=float), np.asarray(res.y, dtype=float)
        o = out["osqp"]
        o["factor_ms"].append((t1 - t0) * 1e3)
        o["admm_ms"].append((t2 - t1) * 1e3)
        o["dynamics_res"].append(qp.dynamics_residual(xo))
        o["violation"].append(_violation(qp, xo))
        o["primal_res"].append(float(res.info.prim_res))
        o["dual_res"].append(float(res.info.dual_res))
        # Riccati-ADMM
        t0 = time.perf_counter()
        ric.factor(qp)
        t1 = time.perf_counter()
        r = ric.solve(qp, iters, wr, yr)
        t2 = time.perf_counter()
        wr, yr = r.w, r.y
        o = out["riccati"]
        o["factor_ms"].append((t1 - t0) * 1e3)
        o["admm_ms"].append((t2 - t1) * 1e3)
        o["dynamics_res"].append(r.dynamics_res)
        o["violation"].append(_violation(qp, r.w))
        o["primal_res"].append(r.primal_res)
        o["dual_res"].append(r.dual_res)
    skip = 1 if n_qps > 1 else 0               # the first QP pays one-off allocations
    summary = {name: {k: _stats(v[skip:]) for k, v in d.items()} for name, d in out.items()}
    for d in summary.values():
        d["per_iter_ms"] = {k: v / max(iters, 1) for k, v in d["admm_ms"].items()}
    return {"n": n, "nx": nx, "nu": nus[-1], "nu_tau": nu_tau, "n_w": base.n_w, "stage_rows": base.n_rows,
            "osqp_rows": int(A.shape[0]), "osqp_nnz": int(A.nnz + sp.triu(P).nnz), "iters": iters,
            "n_qps": n_qps, "rho": rho, "sigma": sigma, "alpha": alpha, "results": summary}


def print_qp_table(r: dict) -> None:
    print(f"stagewise QP: N {r['n']}, nx {r['nx']}, nu {r['nu']} (+{r['nu_tau']} on the torque stages), "
          f"{r['n_w']} variables, {r['stage_rows']} stage rows; OSQP form {r['osqp_rows']} rows, "
          f"{r['osqp_nnz']} nonzeros; {r['iters']} ADMM iterations, {r['n_qps']} QPs, rho {r['rho']}, "
          f"sigma {r['sigma']}, alpha {r['alpha']}")
    print(f"{'backend':>8} {'factor med':>11} {'p90':>7} {'ADMM med':>9} {'p90':>7} {'per it.':>8} "
          f"{'total med':>10} {'dyn. res':>9} {'violation':>10} {'prim res':>9} {'dual res':>9}   [ms]")
    for name, d in r["results"].items():
        tot = d["factor_ms"]["median"] + d["admm_ms"]["median"]
        print(f"{name:>8} {d['factor_ms']['median']:11.3f} {d['factor_ms']['p90']:7.3f} "
              f"{d['admm_ms']['median']:9.3f} {d['admm_ms']['p90']:7.3f} {d['per_iter_ms']['median']:8.4f} "
              f"{tot:10.3f} {d['dynamics_res']['median']:9.1e} {d['violation']['median']:10.1e} "
              f"{d['primal_res']['median']:9.1e} {d['dual_res']['median']:9.1e}")
