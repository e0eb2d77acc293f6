"""A campaign worker: runs jobs one after the other and keeps the loaded NMPC between them.

Building the NMPC (the CasADi model and formulation, the generated code loaded, the QP backend's
structures) takes seconds; a worker builds it once per planner configuration and, for every later
run with that configuration, resets it (``Nmpc.reset``: it then plans exactly as a new one), so a
run costs its simulation only. ``Worker`` is a plain class; the engine makes it a Ray actor.
"""
from __future__ import annotations

import time
from collections import OrderedDict

from wbmpc.campaign.spec import Job


class PlannerCache:
    """Loaded NMPCs by planner configuration (the ``keep`` most recently used)."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._nmpc: OrderedDict = OrderedDict()
        self.builds = 0
        self.last = None              #: the NMPC of the last planner made
        self.last_build_s = 0.0       #: its build time [s] (0: reused)

    def factory(self, delay_s: float, motor_gains: tuple[float, float]):
        """``make(planner_cfg)`` for the harness (``PlannerStep``'s ``make``): a reset NMPC of that
        config if one is loaded, else a new one; ``delay_s``: the lockstep delay; ``motor_gains``: the
        plant's (kp, kd), for the prediction's joint error model."""
        from services.planner.core import make_planner
        from services.planner.nmpc.solver import Nmpc

        def make(pc):
            if pc.mode != "nmpc":
                return make_planner(pc, delay_s, motor_gains=motor_gains)
            t0 = time.monotonic()
            nmpc = self._nmpc.pop(pc, None)
            if nmpc is None:
                nmpc = Nmpc(pc)
                self.builds += 1
                self.last_build_s = time.monotonic() - t0
            else:
                self.last_build_s = 0.0
            self._nmpc[pc] = nmpc
            while len(self._nmpc) > self.keep:
                self._nmpc.popitem(last=False)
            self.last = nmpc
            return make_planner(pc, delay_s, nmpc=nmpc, motor_gains=motor_gains)
        return make


class Worker:
    """Runs campaign jobs (``run(job) -> row``) with a :class:`PlannerCache`."""

    def __init__(self, keep: int = 4):
        import logging
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
        self.cache = PlannerCache(keep)
        self.runs = 0

    def run(self, job: Job) -> dict:
        from wbmpc.campaign.run import run_job
        self.cache.last, self.cache.last_build_s = None, 0.0
        c = job.config
        make = self.cache.factory(c.lockstep.delay_s, (c.motor_sim.kp, c.motor_sim.kd))
        row = run_job(job, make, lambda: self.cache.last)
        row["setup_s"] = self.cache.last_build_s
        self.runs += 1
        return row

    def ping(self) -> int:
        """Ready (imports done): the number of runs made so far."""
        import wbmpc.campaign.run  # noqa: F401  (the heavy imports, once, before the first run)
        import wbmpc.harness  # noqa: F401
        return self.runs
