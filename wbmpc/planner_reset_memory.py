"""The planner's resident memory across clock resets (issue 15): ``python -m wbmpc.planner_reset_memory [N]``.

A realtime PlannerStep (the configured NMPC) plans 20 times from the nominal stance, then N times
the clock goes back to 0 (what ``wbmpc reset`` or a restarted motor_sim does to the planner) and it
plans 20 more; after each episode it prints the process's RSS and anonymous memory and how long the
reset and its 20 plans took. ``--trim`` calls glibc's ``malloc_trim(0)`` at the end (how much of the
growth was heap glibc kept).
"""
from __future__ import annotations

import ctypes
import dataclasses
import gc
import os
import sys
import time

import numpy as np

from shared.config import load_stack_config
from shared.messages import State
from shared.robot.layout import NV
from shared.robot.stance import nominal_qpos
from services.planner.step import PlannerStep


def _mb(field: str) -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field)) / 1024


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    n = int(next((a for a in argv if a.isdigit()), 5))
    cfg = dataclasses.replace(load_stack_config(None), mode="realtime")
    step = PlannerStep(cfg)
    q = nominal_qpos(cfg.planner.stance)

    def episode() -> None:
        for i in range(20):
            step.tick([State(seq=i, t_ns=(i + 1) * 10_000_000, q=q, v=np.zeros(NV), fell=False)])
        gc.collect()
    episode()
    print(f"built: RSS {_mb('VmRSS'):.1f} MB, anonymous {_mb('RssAnon'):.1f} MB", flush=True)
    for k in range(n):
        t0 = time.monotonic()
        episode()
        print(f"reset {k + 1}: {time.monotonic() - t0:.1f} s, RSS {_mb('VmRSS'):.1f} MB, anonymous "
              f"{_mb('RssAnon'):.1f} MB (clock_resets {step.counts['clock_resets']})", flush=True)
    if "--trim" in argv:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        print(f"after malloc_trim(0): RSS {_mb('VmRSS'):.1f} MB, anonymous {_mb('RssAnon'):.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
