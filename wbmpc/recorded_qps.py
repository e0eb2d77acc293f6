"""QPs recorded from the NMPC planner in closed loop (for tests and ``wbmpc bench qp``).

The planner walks in process (lockstep, the harness of ``wbmpc run --transport inproc``) and every
QP (13) it hands to its backend is kept through the backend's observer hook
(``nmpc.backends.backend``): A's values (CSC order of ``Nmpc.A``), the gradient, the bounds and the
knot spacings (``QpData``). The planner object comes along: its ``lay``, ``A`` (sparsity), cost,
scaling and box columns are what a backend is built from.
"""
from __future__ import annotations

import sys

from shared.config import load_stack_config
from shared.messages import VelocityCommand
from services.planner.nmpc.backends.backend import QpData
from wbmpc.harness import run_inproc


def record_walk(dt: float = 0.025, ticks: int = 60, warmup: int = 20, vx: float = 0.5,
                sets: tuple[str, ...] = (), progress: bool = False) -> tuple[list[QpData], object]:
    """(QPs of ``ticks`` planner ticks after ``warmup``, the planner): forward walk at ``vx``."""
    rate = 100.0
    # recorded from the OSQP path (the paper's form with its scaling D, E, which the stagewise
    # map and bench qp start from), whatever the configured default backend
    cfg = load_stack_config(sets=("planner.mode=nmpc", "planner.nmpc.qp_backend=osqp",
                                  f"planner.dt_s={dt}", f"planner.rate_hz={rate}",
                                  f"lockstep.delay_s={1.0 / rate}", *sets), mode="lockstep")
    qps: list[QpData] = []
    box = {}

    def attach(planner):
        box["planner"] = planner
        planner.backend.observers.append(lambda qp: qps.append(qp.copy()))

    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=0.0, wz=0.0, height=cfg.commands.default_height)
    prog = (lambda s: print(f"  recording planner QPs: t = {s:5.2f} s", file=sys.stderr, flush=True)) \
        if progress else None
    run_inproc(cfg, ((0.0, cmd),), (ticks + warmup) / rate, progress=prog, on_planner=attach)
    planner = box["planner"]
    first = planner.cfg.nmpc.init_iterations           # the first tick runs several SQP iterations
    return qps[first - 1 + warmup:first - 1 + warmup + ticks], planner
