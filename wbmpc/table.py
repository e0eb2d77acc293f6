"""`wbmpc table delay`: closed-loop walks, case x delay x delay compensation (lockstep, in process).

Every cell is one run of ``--duration`` simulated seconds from the standing pose with a constant
velocity command (the case), ``lockstep.delay_s`` = the delay, ``planner.delay_compensation`` = the
compensation. It reports whether the robot fell (and when: a run whose robot fell stops
``FALL_TAIL_S`` after the fall) and the tracking error over the second half of the run:
|mean (v_x, v_y) - command| [m/s] (heading frame) and |mean w_z - command| [rad/s]. Runs go one
after the other, or in ``--jobs`` parallel processes; each builds its planner from the derivative
cache.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

#: name -> (vx [m/s], vy [m/s], wz [rad/s])
CASES = {"fwd0.5": (0.5, 0.0, 0.0), "fwd0.8": (0.8, 0.0, 0.0), "back0.5": (-0.5, 0.0, 0.0),
         "lat0.3": (0.0, 0.3, 0.0), "turn1.0": (0.0, 0.0, 1.0), "fwd0.5+turn1.0": (0.5, 0.0, 1.0),
         "fwd1.0": (1.0, 0.0, 0.0), "fwd1.2": (1.2, 0.0, 0.0), "lat0.5": (0.0, 0.5, 0.0)}
DEFAULT_CASES = ("fwd0.5", "fwd0.8", "back0.5", "lat0.3", "turn1.0", "fwd0.5+turn1.0")


def parse_case(text: str) -> tuple[str, tuple[float, float, float]]:
    """A case name of ``CASES`` or ``vx,vy,wz``."""
    if text in CASES:
        return text, CASES[text]
    try:
        vx, vy, wz = (float(x) for x in text.split(","))
    except ValueError:
        from shared.errors import WbmpcError
        raise WbmpcError(f"case {text!r}: a name ({', '.join(CASES)}) or vx,vy,wz") from None
    return text, (vx, vy, wz)


class _Stop(Exception):
    """Ends a run early: the robot has been down for ``FALL_TAIL_S``."""


#: a run whose robot fell goes on this long after the fall, then stops (nothing after it is a figure)
FALL_TAIL_S = 0.2


def run_cell(job: dict, say=None) -> dict:
    """One closed-loop run: the cell's figures. ``say(text)``: progress (every ~30 s of wall time)."""
    from shared.config import load_stack_config
    from shared.messages import State, VelocityCommand
    from wbmpc.harness import run_inproc
    from wbmpc.summary import heading_velocities

    vx, vy, wz = job["command"]
    cfg = load_stack_config(job["config"], sets=(*job["sets"], f"lockstep.delay_s={job['delay']}",
                                                 f"planner.delay_compensation={job['comp']}"), mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=vy, wz=wz, height=job["height"])
    ts, qs, vs = [], [], []
    fell_ns = [None]
    tail_ns = int(FALL_TAIL_S * 1e9)

    def on_message(msg) -> None:
        if not isinstance(msg, State):
            return
        ts.append(msg.t_ns)
        qs.append(np.array(msg.q, dtype=float))
        vs.append(np.array(msg.v, dtype=float))
        if msg.fell and fell_ns[0] is None:
            fell_ns[0] = msg.t_ns
        if fell_ns[0] is not None and msg.t_ns - fell_ns[0] >= tail_ns:
            raise _Stop

    last = [time.monotonic()]

    def progress(sim_s: float) -> None:
        if say is not None and time.monotonic() - last[0] >= 30.0:
            last[0] = time.monotonic()
            say(f"    ... {job['case']} {job['delay'] * 1e3:.0f} ms {job['comp']}: "
                f"{sim_s:.1f} of {job['duration']:.1f} s simulated")

    t0 = time.monotonic()
    try:
        run_inproc(cfg, ((0.0, cmd),), job["duration"], on_message=on_message, progress=progress)
    except _Stop:
        pass
    t, q, v = np.array(ts, dtype=np.int64), np.array(qs), np.array(vs)
    half = t >= t[-1] // 2
    hv = heading_velocities(q[half], v[half]).mean(axis=0)
    fell = fell_ns[0] is not None
    return {"case": job["case"], "delay_s": job["delay"], "compensation": job["comp"], "fell": fell,
            "fall_t_s": fell_ns[0] * 1e-9 if fell else None, "vx": float(hv[0]), "vy": float(hv[1]),
            "wz": float(hv[2]), "err_v": float(np.hypot(hv[0] - vx, hv[1] - vy)),
            "err_wz": float(abs(hv[2] - wz)), "height_mean": float(q[half, 2].mean()),
            "sim_s": float(t[-1] * 1e-9), "wall_s": time.monotonic() - t0}


def markdown(rows: list[dict], cases: list[str], delays: list[float], comps: list[str]) -> str:
    by = {(r["case"], r["delay_s"], r["compensation"]): r for r in rows}
    head = "| case | compensation | " + " | ".join(f"{d * 1e3:.0f} ms" for d in delays) + " |"
    out = [head, "|" + "---|" * (2 + len(delays))]
    for c in cases:
        for comp in comps:
            cells = []
            for d in delays:
                r = by.get((c, d, comp))
                if r is None:
                    cells.append("")
                elif r["fell"]:
                    cells.append(f"**fell** ({r['fall_t_s']:.1f} s)" if r["fall_t_s"] is not None else "**fell**")
                else:
                    cells.append(f"ok {r['err_v']:.2f} / {r['err_wz']:.2f}")
            out.append(f"| {c} | {comp} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def _line(r: dict) -> str:
    return (f"{r['case']:>16} {r['delay_s'] * 1e3:3.0f} ms {r['compensation']:>11}: "
            + (f"FELL at {r['fall_t_s']:.2f} s" if r["fell"] else "ok")
            + f"  vx {r['vx']:+.2f} vy {r['vy']:+.2f} wz {r['wz']:+.2f} err_v {r['err_v']:.2f} "
              f"err_wz {r['err_wz']:.2f} h {r['height_mean']:.3f} ({r['sim_s']:.1f} s simulated in "
              f"{r['wall_s']:.0f} s)")


def cmd_delay(args) -> int:
    from shared.errors import WbmpcError

    cases = [parse_case(c) for c in args.cases]
    if args.jobs < 1:
        raise WbmpcError(f"--jobs {args.jobs}: must be at least 1")
    if not args.duration > 0:
        raise WbmpcError(f"--duration {args.duration}: must be positive")
    sets = tuple(args.set)
    jobs = [{"case": name, "command": cmd, "delay": d, "comp": comp, "duration": args.duration,
             "height": args.height, "config": args.config, "sets": sets}
            for name, cmd in cases for d in args.delays for comp in args.compensation]

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    say(f"{len(jobs)} runs of {args.duration} s (lockstep, in process; a run that falls stops "
        f"{FALL_TAIL_S} s after the fall), {args.jobs} at a time")
    rows = []
    t0 = time.monotonic()

    def done(r: dict) -> None:
        rows.append(r)
        say(f"  [{len(rows)}/{len(jobs)}, {time.monotonic() - t0:.0f} s] {_line(r)}")

    if args.jobs == 1:
        for job in jobs:
            done(run_cell(job, say))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(max_workers=args.jobs) as ex:
            for f in as_completed([ex.submit(run_cell, job) for job in jobs]):
                done(f.result())
    order = {(j["case"], j["delay"], j["comp"]): i for i, j in enumerate(jobs)}
    rows.sort(key=lambda r: order[(r["case"], r["delay_s"], r["compensation"])])   # --jobs > 1: as they came
    print(markdown(rows, [c for c, _ in cases], list(args.delays), list(args.compensation)))
    print(f"cells: ok err_v [m/s] / err_wz [rad/s] over the second half of {args.duration} s, or fell "
          f"(when); lockstep, in process, QP backend {_backend(args)}; {time.monotonic() - t0:.0f} s of wall time")
    if args.json:
        text = json.dumps(rows, indent=2) + "\n"
        if args.json == "-":
            sys.stdout.write(text)
        else:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(text)
    return 0


def _backend(args) -> str:
    from shared.config import load_stack_config
    return load_stack_config(args.config, sets=tuple(args.set)).planner.nmpc.qp_backend


def add_subparsers(sub) -> None:
    from services.planner.options import add_qp_option
    p = sub.add_parser("table", help="closed-loop tables (lockstep, in process)")
    tsub = p.add_subparsers(dest="table", required=True)
    q = tsub.add_parser("delay", help="walks: case x delay x delay compensation, fell or tracking error")
    q.add_argument("--config", default=None, help="stack YAML (default deploy/config/stack.yaml)")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    add_qp_option(q)
    q.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES),
                   help=f"case names ({', '.join(CASES)}) or vx,vy,wz")
    q.add_argument("--delays", nargs="+", type=float, default=[0.0, 0.01, 0.02, 0.03, 0.04], help="[s]")
    q.add_argument("--compensation", nargs="+", choices=("interpolate", "predict"),
                   default=["interpolate", "predict"])
    q.add_argument("--duration", type=float, default=6.0, help="simulated seconds per run")
    q.add_argument("--height", type=float, default=0.65, help="commanded torso height [m]")
    q.add_argument("--jobs", type=int, default=1,
                   help="runs in parallel processes (default 1: one core; each run is CPU bound)")
    q.add_argument("--json", default=None, help="write every cell's figures here ('-': stdout, after the table)")
    q.set_defaults(func=cmd_delay)
