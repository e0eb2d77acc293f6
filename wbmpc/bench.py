"""`wbmpc bench planner`: the paper's Table I columns for this machine.

The planner runs closed loop in process (lockstep, the same harness as `wbmpc run --transport
inproc`) on a scripted walking command; every tick after a warm-up is timed. Figures are wall-clock
times of the planner tick on one core: QP data (gait, references, linearisation and assembly),
QP step (OSQP update = refactorisation, plus the fixed ADMM iterations), line search, total.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from shared.config import load_stack_config
from shared.messages import VelocityCommand
from services.planner.options import COLLISION_MODELS, add_qp_option
from wbmpc.hostref import describe, physics_step_us
from wbmpc.run import write_json

COLUMNS = ("qp_data", "qp_step", "line_search", "total")
#: the tick's time in compiled code (Plan.timing_ms): the generated derivatives (CasADi's C) and the
#: QP solver's calls (the C++ Riccati-ADMM, or OSQP's update and solve)
COMPILED = ("derivatives", "qp_native")


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)),
            "p10": float(np.percentile(x, 10)), "p90": float(np.percentile(x, 90))}


def bench_planner(dt: float, admm_iters: int, collision: str, ticks: int, warmup: int, vx: float,
                  config: str | None = None, sets: tuple[str, ...] = (), cbf: bool = False) -> dict:
    from wbmpc.harness import run_inproc        # here, not at the top: `wbmpc --help` stays light
    rate = 100.0
    cfg = load_stack_config(config, sets=(
        "planner.mode=nmpc", f"planner.dt_s={dt}", f"planner.nmpc.admm_iters={admm_iters}",
        f"planner.nmpc.collision={collision}", f"planner.nmpc.cbf={'true' if cbf else 'false'}",
        f"planner.rate_hz={rate}", f"lockstep.delay_s={1.0 / rate}", *sets), mode="lockstep")
    plans = []
    sizes = {}
    cpu_ms: list[float] = []

    def time_cpu(planner):
        """Thread CPU time of every tick (robust to a shared machine: waiting for a core is not counted)."""
        plan = planner.plan

        def timed(*a, **k):
            c0 = time.thread_time()
            out = plan(*a, **k)
            cpu_ms.append((time.thread_time() - c0) * 1e3)
            return out
        planner.plan = timed

    def keep(msg):
        if msg.KIND == "plan":
            plans.append(msg)

    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=0.0, wz=0.0,
                          height=cfg.commands.default_height)
    duration = (ticks + warmup) / rate
    print(f"bench planner: QP backend {cfg.planner.nmpc.qp_backend}, dt {dt} s, {admm_iters} ADMM iterations, "
          f"collision {collision}{' + CBF' if cbf else ''}, "
          f"{ticks} timed ticks after {warmup} warm-up, walking v_x = {vx} m/s in closed loop ...",
          file=sys.stderr, flush=True)
    trace = run_inproc(cfg, ((0.0, cmd),), duration, on_message=keep,
                       progress=lambda s: print(f"  t = {s:5.2f} s", file=sys.stderr, flush=True),
                       planner_out=sizes, on_planner=time_cpu)
    timed = plans[warmup:warmup + ticks]
    out = {"qp_backend": cfg.planner.nmpc.qp_backend, "dt": dt, "admm_iters": admm_iters,
           "collision": collision, "cbf": bool(cbf), "ticks": len(timed),
           "fell": bool(trace.fell), **sizes.get("size", {})}
    for c in COLUMNS + ("qp_update", "qp_admm") + COMPILED:
        out[f"{c}_ms"] = _stats(np.array([p.timing_ms[c] for p in timed]))
    out["compiled_ms"] = _stats(np.array([sum(p.timing_ms[c] for c in COMPILED) for p in timed]))
    # the tick's share in compiled code (mean over the ticks): generated derivatives + QP solver calls
    out["compiled_share"] = out["compiled_ms"]["mean"] / out["total_ms"]["mean"]
    out["cpu_ms"] = _stats(np.array(cpu_ms[warmup:warmup + ticks]))
    out["_ticks"] = {**{c: [p.timing_ms[c] for p in timed] for c in COLUMNS}, "cpu": cpu_ms[warmup:warmup + ticks]}
    out["primal_res"] = _stats(np.array([p.residuals["primal"] for p in timed]))
    out["dual_res"] = _stats(np.array([p.residuals["dual"] for p in timed]))
    if collision == "full":
        out["collision_min_m"] = float(min(p.margins["collision"] for p in timed))
    out["host_mj_step_us"] = physics_step_us(cfg=cfg)     # the machine's speed, right after the ticks
    return out


#: the rows of the paper's Table I (dt [s], collision model, CBF), and the dt 25 ms simple model as
#: the reference of the relative costs at dt 25 ms
TABLE_ROWS = ((0.05, "simple", False), (0.05, "full", False), (0.025, "simple", False),
              (0.025, "full", False), (0.025, "full", True))
PAPER_ROWS = {(0.05, "simple", False): "paper row 1", (0.05, "full", False): "paper +9 % (full)",
              (0.025, "full", False): "paper row 3", (0.025, "full", True): "paper +2.7 % (CBF)"}


def _label(r: dict) -> str:
    return f"{r['collision']}{' + CBF' if r.get('cbf') else ''}"


def pool_rounds(runs: list[dict]) -> dict:
    """One row from several runs of it: the ticks of every run pooled, the statistics over them."""
    out = {k: v for k, v in runs[0].items() if k != "_ticks"}
    for c in COLUMNS:
        out[f"{c}_ms"] = _stats(np.concatenate([r["_ticks"][c] for r in runs]))
    out["cpu_ms"] = _stats(np.concatenate([r["_ticks"]["cpu"] for r in runs]))
    out["ticks"] = sum(r["ticks"] for r in runs)
    out["rounds"] = len(runs)
    out["fell"] = any(r["fell"] for r in runs)
    out["round_total_median_ms"] = [r["total_ms"]["median"] for r in runs]
    out["round_cpu_median_ms"] = [r["cpu_ms"]["median"] for r in runs]
    return out


def print_table1(rows: list[dict], key: str = "total_ms") -> None:
    """The Table I rows with the relative cost of the full model (vs simple, same dt) and of the
    CBF (vs full without it, same dt): on the median of the tick's thread CPU time and on the 10th
    percentile of its wall time (on a shared machine the wall-clock median measures the load)."""
    by = {(r["dt"], r["collision"], bool(r.get("cbf"))): r for r in rows}
    print(f"{'dt [ms]':>8} {'model':>14} {'QP data':>8} {'QP step':>8} {'line s.':>8} {'total med':>10} "
          f"{'total p10':>10} {'CPU med':>8} {'rel. p10':>9} {'rel. CPU':>9}   [ms; QP data/step/line s. medians]")
    for r in rows:
        k = (r["dt"], r["collision"], bool(r.get("cbf")))
        ref = by.get((r["dt"], "full", False)) if k[2] else by.get((r["dt"], "simple", False))
        rel = rel_c = ""
        if ref is not None and ref is not r:
            rel = f"{100 * (r['total_ms']['p10'] / ref['total_ms']['p10'] - 1):+.1f} %"
            rel_c = f"{100 * (r['cpu_ms']['median'] / ref['cpu_ms']['median'] - 1):+.1f} %"
        print(f"{r['dt'] * 1e3:8.0f} {_label(r):>14} {r['qp_data_ms']['median']:8.2f} {r['qp_step_ms']['median']:8.2f} "
              f"{r['line_search_ms']['median']:8.2f} {r['total_ms']['median']:10.2f} {r['total_ms']['p10']:10.2f} "
              f"{r['cpu_ms']['median']:8.2f} {rel:>9} {rel_c:>9}   {r['n_constraints']} rows, {r['ticks']} ticks"
              f"{'  FELL' if r['fell'] else ''}")


def print_table(r: dict) -> None:
    print(f"problem: {r['n_variables']} variables, {r['n_constraints']} constraints, "
          f"{r['nnz']} nonzeros (A and P)")
    print(f"{'dt [ms]':>8} {'collision':>10} {'QP data':>9} {'QP step':>9} {'line s.':>9} "
          f"{'total mean (std)':>18} {'median':>8} {'p90':>8}   [ms, {r['ticks']} ticks]")
    t = r["total_ms"]
    print(f"{r['dt'] * 1e3:8.0f} {_label(r):>10} {r['qp_data_ms']['mean']:9.2f} "
          f"{r['qp_step_ms']['mean']:9.2f} {r['line_search_ms']['mean']:9.2f} "
          f"{t['mean']:10.2f} ({t['std']:.2f}) {t['median']:8.2f} {t['p90']:8.2f}")
    what = ("OSQP update (refactorisation)" if r.get("qp_backend", "osqp") == "osqp"
            else "stagewise assembly + Riccati factorisation")
    print(f"QP backend {r.get('qp_backend', 'osqp')}; QP step split: {what} {r['qp_update_ms']['mean']:.2f} ms, "
          f"{r['admm_iters']} ADMM iterations {r['qp_admm_ms']['mean']:.2f} ms "
          f"({r['qp_admm_ms']['mean'] / max(r['admm_iters'], 1):.3f} ms each)")
    c = r["cpu_ms"]
    print(f"planner tick CPU time (thread, the whole plan call): median {c['median']:.2f} ms, p90 {c['p90']:.2f} ms")
    if "compiled_ms" in r:
        share = r["compiled_share"]
        print(f"in compiled code: {r['compiled_ms']['mean']:.2f} ms of the {t['mean']:.2f} ms tick "
              f"({100 * share:.0f} %; mean): generated derivatives {r['derivatives_ms']['mean']:.2f} ms, "
              f"QP solver {r['qp_native_ms']['mean']:.2f} ms; outside compiled code (Python, NumPy) "
              f"{t['mean'] - r['compiled_ms']['mean']:.2f} ms ({100 * (1 - share):.0f} %)")
    if "host_mj_step_us" in r:
        print(describe(r["host_mj_step_us"]))
    print(f"QP residuals after {r['admm_iters']} iterations: primal median {r['primal_res']['median']:.2e}, "
          f"dual median {r['dual_res']['median']:.2e}; robot fell during the run: {r['fell']}")


KERNEL_CASES = (("simple", False), ("full", False), ("full", True))


def bench_kernels(dt: float, repeats: int = 60, sets: tuple[str, ...] = ()) -> list[dict]:
    """The pieces of a tick on identical data, for simple, full and full + CBF, the cases
    interleaved sample by sample (so that they see the same load): the linearisation (generated
    derivatives, and the CBF rows), one QP solve of the same QP (the backend's dual warm start
    restored before each), the whole plan call (a walking command, the state advanced 10 ms per
    call); thread CPU time [ms], the fastest and the median of ``repeats``."""
    from shared.messages import State
    from shared.robot.stance import nominal_qpos
    from services.planner.nmpc.solver import Nmpc
    cases = []
    for coll, cbf in KERNEL_CASES:
        cfg = load_stack_config(sets=("planner.mode=nmpc", f"planner.dt_s={dt}", f"planner.nmpc.collision={coll}",
                                      f"planner.nmpc.cbf={'true' if cbf else 'false'}", *sets))
        n = Nmpc(cfg.planner)
        q0 = nominal_qpos(cfg.planner.stance)
        qps = []
        n.backend.observers.append(lambda qp, qps=qps: qps.append(qp.copy()))
        cases.append({"coll": coll, "cbf": cbf, "n": n, "q0": q0, "qps": qps, "k": 0, "cfg": cfg,
                      "t": {"linearize": [], "qp_solve": [], "plan": []}})
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.5, vy=0.0, wz=0.0, height=0.65)

    def tick(c):
        c["n"].plan(State(seq=c["k"], t_ns=c["k"] * 10_000_000, q=c["q0"], v=np.zeros(24), fell=False), cmd)
        c["k"] += 1

    def cpu(f) -> float:
        t = time.thread_time()
        f()
        return (time.thread_time() - t) * 1e3
    for c in cases:
        for _ in range(3):
            tick(c)
        c["z"], c["qp"], c["y"] = c["n"].z.copy(), c["qps"][-1], c["n"].backend.y.copy()
    for _ in range(repeats):
        for c in cases:
            n, z, qp = c["n"], c["z"], c["qp"]
            c["t"]["linearize"].append(cpu(lambda: n.linearize(z, z[:48])))

            def solve():
                n.backend.y = c["y"].copy()
                n.backend.solve(qp.Ax, qp.q, qp.l, qp.u, qp.dt)
            c["t"]["qp_solve"].append(cpu(solve))
            c["t"]["plan"].append(cpu(lambda: tick(c)))
    out = []
    for c in cases:
        r = {"collision": c["coll"], "cbf": c["cbf"], "dt": dt, "n_constraints": c["n"].lay.n_rows,
             "qp_backend": c["cfg"].planner.nmpc.qp_backend, "repeats": repeats}
        for k, v in c["t"].items():
            r[f"{k}_ms"] = float(np.min(v))
            r[f"{k}_median_ms"] = float(np.median(v))
        out.append(r)
    return out


def print_kernels(rows: list[dict]) -> None:
    base, full = rows[0], rows[1]
    print(f"kernels, fastest of the repeats (thread CPU) [ms], dt {rows[0]['dt'] * 1e3:.0f} ms, "
          f"QP backend {rows[0]['qp_backend']}:")
    print(f"{'model':>12} {'linearize':>10} {'QP solve':>9} {'plan call':>10} {'rel. plan':>10} "
          f"{'plan med':>9} {'rel. med':>9}   rows   (fastest, and the median, of {rows[0]['repeats']} interleaved)")
    for r in rows:
        ref = full if r["cbf"] else base
        rel = "" if r is ref else f"{100 * (r['plan_ms'] / ref['plan_ms'] - 1):+.1f} %"
        relm = "" if r is ref else f"{100 * (r['plan_median_ms'] / ref['plan_median_ms'] - 1):+.1f} %"
        print(f"{r['collision'] + (' + CBF' if r['cbf'] else ''):>12} {r['linearize_ms']:10.3f} {r['qp_solve_ms']:9.3f} "
              f"{r['plan_ms']:10.3f} {rel:>10} {r['plan_median_ms']:9.3f} {relm:>9}   {r['n_constraints']}")


def main_bench(args) -> int:
    if args.kernels:
        rows = bench_kernels(args.dt, sets=tuple(args.set))
        print_kernels(rows)
        if args.json:
            write_json({"kernels": rows}, args.json)
        return 0
    if args.table:
        runs: dict = {k: [] for k in TABLE_ROWS}
        for _ in range(args.rounds):            # the rows interleaved, round after round
            for dt, coll, cbf in TABLE_ROWS:
                runs[(dt, coll, cbf)].append(bench_planner(dt, args.admm_iters, coll, args.ticks, args.warmup,
                                                           args.vx, args.config, tuple(args.set), cbf))
        rows = [pool_rounds(runs[k]) for k in TABLE_ROWS]
        for r in rows:
            print_table(r)
        print_table1(rows)
        if args.json:
            write_json({"rows": rows}, args.json)
        return 0
    r = bench_planner(args.dt, args.admm_iters, args.collision, args.ticks, args.warmup, args.vx,
                      args.config, tuple(args.set), args.cbf)
    r.pop("_ticks")
    print_table(r)
    if args.json:
        write_json(r, args.json)
    return 0


def main_bench_qp(args) -> int:
    from wbmpc.bench_qp import bench_qp, print_qp_table

    r = bench_qp(ticks=args.ticks, warmup=args.warmup, iters=tuple(args.admm_iters), vx=args.vx,
                 cases=tuple(args.case), precision=args.precision, exact=args.exact)
    print_qp_table(r)
    if args.json:
        write_json(r, args.json)
    return 0


def add_subparsers(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (figures, not tests)")
    bs = p.add_subparsers(dest="bench", required=True)
    b = bs.add_parser("planner", help="NMPC tick timing: the paper's Table I columns")
    b.add_argument("--dt", type=float, default=0.025, help="knot spacing [s] (0.025 -> N 32, 0.05 -> N 16)")
    b.add_argument("--admm-iters", type=int, default=20)
    b.add_argument("--collision", choices=COLLISION_MODELS, default="simple",
                   help="self-collision model: simple (a plane at the left foot) or full (19 sphere pairs)")
    b.add_argument("--cbf", action="store_true", help="the CBF (11) at k = 0 on the collision rows")
    b.add_argument("--table", action="store_true",
                   help="the rows of Table I (dt 50 simple, dt 50 full, dt 25 simple, dt 25 full, "
                        "dt 25 full + CBF) and the relative costs; ignores --dt, --collision, --cbf")
    b.add_argument("--kernels", action="store_true",
                   help="the tick's pieces on identical data (fastest of 40, thread CPU) for simple, full, "
                        "full + CBF at --dt")
    b.add_argument("--rounds", type=int, default=1, help="--table: runs of every row, interleaved (ticks pooled)")
    add_qp_option(b)
    b.add_argument("--ticks", type=int, default=200, help="timed planner ticks (>= 200 for the table)")
    b.add_argument("--warmup", type=int, default=20)
    b.add_argument("--vx", type=float, default=0.5, help="walking command [m/s]")
    b.add_argument("--config", default=None)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--json", default=None, help="write the figures as JSON ('-' for stdout)")
    b.set_defaults(func=main_bench)
    b = bs.add_parser("qp", help="Riccati-ADMM (compiled) vs OSQP on the same QPs recorded from the planner")
    b.add_argument("--admm-iters", type=int, nargs="+", default=[20, 200], help="fixed iterations (each a case)")
    b.add_argument("--case", nargs="+", choices=("N32", "N16"), default=["N32", "N16"],
                   help="N32: dt 25 ms; N16: dt 50 ms (compiles its derivatives on first use)")
    b.add_argument("--ticks", type=int, default=60, help="recorded consecutive planner QPs (the first is not timed)")
    b.add_argument("--warmup", type=int, default=20, help="planner ticks before recording")
    b.add_argument("--vx", type=float, default=0.5, help="walking command while recording [m/s]")
    b.add_argument("--precision", choices=("single", "double"), default=None,
                   help="the Riccati rows' x-update products (default: the planner's riccati_precision)")
    b.add_argument("--exact", action="store_true",
                   help="also solve every QP to convergence and report each backend's step error against it")
    b.add_argument("--json", default=None, help="write the figures as JSON ('-' for stdout)")
    b.set_defaults(func=main_bench_qp)
    from wbmpc.bench_stack import add_parser as add_stack_parser
    add_stack_parser(bs, add_qp_option)
    from wbmpc.bench_soak import add_parser as add_soak
    add_soak(bs)
    from wbmpc.bench_push import add_parser as add_push
    add_push(bs)
