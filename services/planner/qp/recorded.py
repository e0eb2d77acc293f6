"""QPs recorded from the NMPC planner in closed loop (for tests and ``wbmpc bench qp``).

The planner walks in process (lockstep, the harness of ``wbmpc run --transport inproc``) and every
QP (13) it hands to its backend is kept: A's values (CSC order of ``Nmpc.A``), the gradient, the
bounds and the knot spacings. The planner object comes along: its ``lay``, ``A`` (sparsity),
cost, scaling and box columns are what a backend is built from.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from shared.config import load_stack_config
from shared.messages import VelocityCommand


@dataclass(frozen=True)
class RecordedQp:
    Ax: np.ndarray
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    dt: np.ndarray


def record_walk(dt: float = 0.025, ticks: int = 60, warmup: int = 20, vx: float = 0.5,
                sets: tuple[str, ...] = (), progress: bool = False):
    """(QPs of ``ticks`` planner ticks after ``warmup``, the planner): forward walk at ``vx``."""
    from wbmpc.harness import run_inproc

    rate = 100.0
    cfg = load_stack_config(sets=("planner.mode=nmpc", f"planner.dt_s={dt}", f"planner.rate_hz={rate}",
                                  f"lockstep.delay_s={1.0 / rate}", *sets), mode="lockstep")
    qps: list[RecordedQp] = []
    box = {}

    def spy(planner):
        box["planner"] = planner
        solve = planner.backend.solve

        def recording_solve(Ax, q, l, u, dts):
            qps.append(RecordedQp(Ax.copy(), q.copy(), l.copy(), u.copy(), np.array(dts, dtype=float)))
            return solve(Ax, q, l, u, dts)
        planner.backend.solve = recording_solve

    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=0.0, wz=0.0, height=cfg.commands.default_height)
    prog = (lambda s: print(f"  recording planner QPs: t = {s:5.2f} s", file=sys.stderr, flush=True)) \
        if progress else None
    run_inproc(cfg, ((0.0, cmd),), (ticks + warmup) / rate, progress=prog, on_planner=spy)
    planner = box["planner"]
    first = planner.cfg.nmpc.init_iterations           # the first tick runs several SQP iterations
    return qps[first - 1 + warmup:first - 1 + warmup + ticks], planner
