"""`wbmpc table delay`: closed-loop walks, case x delay x delay compensation (lockstep, in process).

Every cell is one run of ``--duration`` simulated seconds from the standing pose with a constant
velocity command (the case), ``lockstep.delay_s`` = the delay, ``planner.delay_compensation`` = the
compensation. It reports whether the robot fell and the tracking error over the second half of the
run: |mean (v_x, v_y) - command| [m/s] (heading frame) and |mean w_z - command| [rad/s]. Runs go in
parallel processes (``--jobs``); each builds its planner from the derivative cache.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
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


def run_cell(job: dict) -> dict:
    """One closed-loop run (in a worker process): the cell's figures."""
    from shared.config import load_stack_config
    from shared.messages import VelocityCommand
    from wbmpc.harness import run_inproc
    from wbmpc.summary import heading_velocities

    vx, vy, wz = job["command"]
    cfg = load_stack_config(job["config"], sets=(*job["sets"], f"lockstep.delay_s={job['delay']}",
                                                 f"planner.delay_compensation={job['comp']}"), mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=vy, wz=wz, height=job["height"])
    t0 = time.monotonic()
    tr = run_inproc(cfg, ((0.0, cmd),), job["duration"])
    t, q, v = tr.arrays()
    half = t >= t[-1] // 2
    hv = heading_velocities(q[half], v[half]).mean(axis=0)
    fall_t = None
    if tr.fell:
        from shared.robot.conventions import quat_to_rot
        for i in range(len(q)):
            R = quat_to_rot(*q[i, 3:7])
            if q[i, 2] < cfg.motor_sim.fall_height or np.arccos(np.clip(R[2, 2], -1, 1)) > cfg.motor_sim.fall_tilt:
                fall_t = float(t[i] * 1e-9)
                break
    return {"case": job["case"], "delay_s": job["delay"], "compensation": job["comp"], "fell": bool(tr.fell),
            "fall_t_s": fall_t, "vx": float(hv[0]), "vy": float(hv[1]), "wz": float(hv[2]),
            "err_v": float(np.hypot(hv[0] - vx, hv[1] - vy)), "err_wz": float(abs(hv[2] - wz)),
            "height_mean": float(q[half, 2].mean()), "wall_s": time.monotonic() - t0}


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


def cmd_delay(args) -> int:
    cases = [parse_case(c) for c in args.cases]
    sets = tuple(args.set)
    jobs = [{"case": name, "command": cmd, "delay": d, "comp": comp, "duration": args.duration,
             "height": args.height, "config": args.config, "sets": sets}
            for name, cmd in cases for d in args.delays for comp in args.compensation]
    print(f"{len(jobs)} runs of {args.duration} s, {args.jobs} at a time", file=sys.stderr, flush=True)
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        for r in ex.map(run_cell, jobs):
            rows.append(r)
            print(f"  {r['case']:>16} {r['delay_s'] * 1e3:3.0f} ms {r['compensation']:>11}: "
                  f"{'FELL' if r['fell'] else 'ok  '} vx {r['vx']:+.2f} vy {r['vy']:+.2f} wz {r['wz']:+.2f} "
                  f"err_v {r['err_v']:.2f} err_wz {r['err_wz']:.2f} h {r['height_mean']:.3f} ({r['wall_s']:.0f} s)",
                  file=sys.stderr, flush=True)
    print(markdown(rows, [c for c, _ in cases], list(args.delays), list(args.compensation)))
    print("cells: ok err_v [m/s] / err_wz [rad/s] over the second half, or fell (first time out of "
          "bounds); lockstep, in process")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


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
    q.add_argument("--jobs", type=int, default=2, help="runs in parallel")
    q.add_argument("--json", default=None, help="write every cell's figures here")
    q.set_defaults(func=cmd_delay)
