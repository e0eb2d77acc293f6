"""planner node: state and command inboxes -> PlannerStep -> plan (services/planner/step.py).

realtime: ticks at ``planner.rate_hz`` of wall time on the shared ticker, each from the newest
state; a tick that overruns its period starts the next one at once (``rebase_after_s = 0``), so a
slow planner degrades to a lower rate without a burst (``overruns`` counted). lockstep: one tick
per state as it arrives (the step plans on the planner period's multiples).
"""
from __future__ import annotations

import argparse
import logging
import threading

from shared.config import StackConfig
from shared.messages import State, VelocityCommand
from shared.ticker import Every, Rate, Ticker
from shared.transport import Node
from shared.service import freeze_gc
from services.planner.step import PlannerStep

log = logging.getLogger(__name__)


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "planner", remap=getattr(args, "remap", ()))
    t = node.topics
    # realtime: the newest of the 1 kHz states waits in a Zenoh ring, decoded when a tick takes it
    states = node.inbox(t.state, State.decode, ring=None if cfg.mode == "lockstep" else 1)
    cmds = node.inbox(t.cmd_velocity, VelocityCommand.decode)
    step = PlannerStep(cfg)
    diag_due, rate = Every(cfg.planner.diag_period_s), Rate()
    node.announce()
    log.info("planner up (%s, %s mode, %.0f Hz)", cfg.mode, cfg.planner.mode, cfg.planner.rate_hz)
    if hasattr(step.planner, "size"):
        p = step.planner
        log.info("NMPC N=%d, QP backend %s: %s; derivatives %s", p.n, p.backend.name, p.size,
                 f"compiled in {p.compile_s:.1f} s" if p.compile_s else "from the cache")
        c = getattr(p, "coarse", None)
        if c is not None:
            log.info("coarse NMPC N=%d (dt %.3f s) for slow ticks: %s; derivatives %s", c.n, c.dt, c.size,
                     f"compiled in {c.compile_s:.1f} s" if c.compile_s else "from the cache")
    ticker = Ticker(step.period_ns * 1e-9, rebase_after_s=0.0)
    frozen = False

    def figures() -> dict:
        return {**step.figures(), "overruns": ticker.overruns, "cmd_received": cmds.received,
                "bad_dropped": states.bad + cmds.bad, "rate_hz": rate(step.counts["plans"])}

    try:
        while not stop.is_set():
            if diag_due():
                node.publish_diag(step.last_t, figures())
            if step.lockstep:
                st = states.get(timeout=0.05)
                plan = None if st is None else step.tick([st], cmds.drain())
            else:
                plan = step.tick(states.drain(), cmds.drain())
            step.notes.log_to(log)
            if plan is not None and not stop.is_set():   # stopping: nothing more to peers going away
                if not frozen:
                    # set up, and the first solve's caches made: frozen before the first plan goes
                    # out, while motor_sim still holds its clock at t = 0 for it (after it, the
                    # collection (~0.2 s in a realtime start here) ran on the plant's clock, and
                    # the second plan came 0.11 s of simulated time after the first)
                    frozen = True
                    log.info("garbage collector: %d set-up objects frozen", freeze_gc())
                node.put(t.plan, plan)
            if not step.lockstep:
                ticker.wait(stop)
        log.info("planner stopped at t = %.3f s: %s", step.last_t * 1e-9, figures())
        return 0
    finally:
        node.close()
