"""`wbmpc campaign run | status | report`: experiment campaigns (paper section III) on Ray."""
from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from shared.errors import WbmpcError


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def outcome(row: dict) -> str:
    if row.get("error"):
        return f"ERROR {row['error'][:80]}"
    parts = []
    if row["fell"]:
        parts.append(f"fell at {row['fall_time_s']:.2f} s")
    if row["self_collision"]:
        parts.append(f"self-collision at {row['collision_time_s']:.2f} s")
    return ", ".join(parts) if parts else "ok"


class Progress:
    """A bar with the ETA on a terminal (redrawn in place), one plain line per run otherwise."""

    def __init__(self, total: int, done: int, todo: int, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.total, self.done, self.todo = total, done, todo
        self.here = 0
        self.ok = 0
        self.t0 = time.monotonic()

    def row(self, row: dict) -> None:
        self.done += 1
        self.here += 1
        self.ok += bool(row["success"])
        el = time.monotonic() - self.t0
        eta = el / self.here * (self.todo - self.here)
        if self.tty:
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            line = (f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} runs, "
                    f"{self.ok} ok this time, {_clock(el)} elapsed, ETA {_clock(eta)}   ")
            self.stream.write(line)
            self.stream.flush()
        else:
            print(f"[{self.done}/{self.total}] {row['run_id']}: {outcome(row)} (cpu {row['cpu_s']:.1f} s, "
                  f"wall {row['wall_s']:.1f} s) elapsed {_clock(el)}, ETA {_clock(eta)}",
                  file=self.stream, flush=True)

    def end(self) -> None:
        if self.tty and self.here:
            self.stream.write("\n")
            self.stream.flush()


def cost(rows: list[dict]) -> dict:
    """Per-run cost of finished runs: wall and CPU time, runs per core-hour, CPU per simulated second."""
    rows = [r for r in rows if r.get("cpu_s") is not None]
    if not rows:
        return {"runs": 0}
    import numpy as np
    cpu = np.array([r["cpu_s"] for r in rows])
    wall = np.array([r["wall_s"] for r in rows])
    setup = np.array([r.get("setup_s") or 0.0 for r in rows])
    sim = np.array([r["sim_time_s"] for r in rows])
    steady = setup == 0.0
    return {"runs": len(rows), "cpu_s_total": float(cpu.sum()), "wall_s_total": float(wall.sum()),
            "sim_s_total": float(sim.sum()), "setup_s_total": float(setup.sum()),
            "cpu_s_per_run": {"mean": float(cpu.mean()), "median": float(np.median(cpu))},
            "wall_s_per_run": {"mean": float(wall.mean()), "median": float(np.median(wall))},
            "runs_per_core_hour": float(3600.0 * len(rows) / cpu.sum()) if cpu.sum() > 0 else None,
            "cpu_per_sim_s": float(cpu.sum() / sim.sum()) if sim.sum() > 0 else None,
            "cpu_per_sim_s_without_setup": (float(cpu[steady].sum() / sim[steady].sum())
                                            if steady.any() and sim[steady].sum() > 0 else None)}


def counts(rows: list[dict]) -> dict:
    return {"done": len(rows), "success": sum(bool(r["success"]) for r in rows),
            "fell": sum(bool(r["fell"]) for r in rows),
            "self_collision": sum(bool(r["self_collision"]) for r in rows),
            "errors": sum(bool(r.get("error")) for r in rows)}


def cmd_run(args) -> int:
    from wbmpc.campaign.engine import run_jobs
    from wbmpc.campaign.spec import expand, identity_hash, load_spec
    from wbmpc.campaign.store import Store

    if args.workers is not None and args.workers < 1:
        raise WbmpcError(f"--workers {args.workers}: at least 1")
    if args.max_runs is not None and args.max_runs < 1:
        raise WbmpcError(f"--max-runs {args.max_runs}: at least 1")
    spec = load_spec(args.spec)
    jobs, ident = expand(spec)
    ihash = identity_hash(ident)
    store = Store(args.out)
    if store.exists():
        meta = store.meta()
        if not args.resume:
            raise WbmpcError(f"{args.out} holds campaign {meta.get('name')!r} already "
                             f"({len(store.rows())} of {meta.get('runs')} runs done): --resume to go on, "
                             f"or another --out")
        if meta.get("identity") != ihash:
            raise WbmpcError(f"{args.out}: the campaign there was started from another spec or config "
                             f"(identity {meta.get('identity')}, now {ihash}); resume it with the same "
                             f"spec and config, or use another --out")
    else:
        store.create({"name": spec.name, "spec_file": str(Path(args.spec)), "identity": ihash,
                      "runs": len(jobs), "cells": ident["cells"], "runs_per_cell": spec.runs,
                      "duration_s": spec.duration_s, "spec": spec.as_dict(),
                      "created": time.strftime("%Y-%m-%d %H:%M:%S %Z")})
        shutil.copyfile(args.spec, store.root / "spec.yaml")
    done = {r["run_id"] for r in store.rows()}
    todo = [j for j in jobs if j.run_id not in done]
    n_todo = len(todo) if args.max_runs is None else min(len(todo), args.max_runs)
    _say(f"campaign {spec.name}: {len(jobs)} runs of {spec.duration_s:g} s ({len(ident['cells'])} cells x "
         f"{spec.runs}); {len(done)} done, {n_todo} to run now"
         + (f" (--max-runs {args.max_runs})" if args.max_runs is not None else ""))
    progress = Progress(len(jobs), len(done), n_todo)
    store.open()
    try:
        stored, interrupted = run_jobs(todo, store, args.workers, args.ray, args.max_runs, progress.row, _say)
    finally:
        progress.end()
        store.close()
    rows = store.rows()
    table = store.write_table()
    c = counts(rows)
    _say(f"{c['done']} of {len(jobs)} runs done: {c['success']} successes, {c['fell']} falls, "
         f"{c['self_collision']} self-collisions, {c['errors']} errors; table: {table}")
    if c["done"] < len(jobs):
        _say(f"not finished: `wbmpc campaign run {args.spec} --out {args.out} --resume` goes on")
    return 130 if interrupted else 0


def cmd_status(args) -> int:
    from wbmpc.campaign.store import Store
    store = Store(args.dir)
    meta = store.meta()
    rows = store.rows()
    c = counts(rows)
    out = {"name": meta["name"], "runs": meta["runs"], **c, "remaining": meta["runs"] - c["done"],
           "cost": cost(rows)}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"campaign {meta['name']} in {args.dir}: {c['done']} of {meta['runs']} runs done "
          f"({out['remaining']} to go); {c['success']} successes, {c['fell']} falls, "
          f"{c['self_collision']} self-collisions, {c['errors']} errors")
    k = out["cost"]
    if k["runs"]:
        print(f"cost: {k['cpu_s_per_run']['mean']:.1f} s CPU and {k['wall_s_per_run']['mean']:.1f} s wall "
              f"per run (mean), {k['runs_per_core_hour']:.0f} runs per core-hour, "
              f"{k['cpu_per_sim_s']:.2f} CPU s per simulated s (set-up included; "
              + (f"{k['cpu_per_sim_s_without_setup']:.2f} without)"
                 if k['cpu_per_sim_s_without_setup'] is not None else "no run without set-up)"))
    return 0


def cmd_report(args) -> int:
    from wbmpc.campaign.report import write_report
    paths = write_report(Path(args.dir), Path(args.out) if args.out else None)
    for p in paths:
        print(p)
    return 0


def add_subparsers(sub) -> None:
    p = sub.add_parser("campaign", help="experiment campaigns: many closed-loop runs over a grid of "
                                        "factors, on Ray (paper section III)")
    csub = p.add_subparsers(dest="campaign", required=True)
    q = csub.add_parser("run", help="run a campaign (or the rest of one: --resume)",
                        description="Runs every run of SPEC not yet stored in --out, on a local Ray "
                                    "instance (--workers CPUs) or an existing cluster (--ray).")
    q.add_argument("spec", help="campaign file, e.g. campaigns/smoke.yaml")
    q.add_argument("--out", required=True, help="campaign folder (the store, results.parquet, the report)")
    q.add_argument("--workers", type=int, default=None,
                   help="workers (one CPU each; default: 1 locally, the cluster's CPUs with --ray)")
    q.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="an existing Ray cluster (e.g. 127.0.0.1:6379) instead of a local instance")
    q.add_argument("--resume", action="store_true", help="go on with the campaign in --out (same spec)")
    q.add_argument("--max-runs", type=int, default=None,
                   help="stop after this many runs (the rest with --resume)")
    q.set_defaults(func=cmd_run)
    q = csub.add_parser("status", help="how many runs of a campaign are done, and what they cost")
    q.add_argument("dir", help="campaign folder")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=cmd_status)
    q = csub.add_parser("report", help="plots (PNG) in the paper's form and a Markdown summary")
    q.add_argument("dir", help="campaign folder")
    q.add_argument("--out", default=None, help="folder of the report (default DIR/report)")
    q.set_defaults(func=cmd_report)
