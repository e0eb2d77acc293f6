"""planner node: solves a plan from the state, publishes it with its timing.

realtime: ticks at ``planner.rate_hz`` of wall time with absolute deadlines (overruns counted), each
from the newest state. lockstep: one plan from every state whose t is a multiple of the planner
period, in order (the interpolator and motor_sim wait for it).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time

from shared.config import StackConfig
from shared.messages import State, VelocityCommand
from shared.transport import Node
from services.planner.core import CommandBook, make_planner

log = logging.getLogger(__name__)


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "planner")
    t = node.topics
    states = node.inbox(t.state, State.decode)
    cmds = node.inbox(t.cmd_velocity, VelocityCommand.decode)
    planner = make_planner(cfg.planner)
    book = CommandBook(VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0,
                                       height=cfg.commands.default_height))
    lockstep = cfg.mode == "lockstep"
    period_ns = int(round(1e9 / cfg.planner.rate_hz))
    period_s = period_ns * 1e-9
    counts = {"plans": 0, "overruns": 0, "states_skipped": 0}
    last_total = [0.0]
    last_t = 0
    next_diag = 0.0
    node.announce()
    log.info("planner up (%s, %s mode, %.0f Hz)", cfg.mode, cfg.planner.mode, cfg.planner.rate_hz)

    def publish(st: State) -> None:
        for c in cmds.drain():
            book.add(c, st.t_ns)
        plan = planner.plan(st, book.at(st.t_ns))
        plan = dataclasses.replace(plan, seq=node.next_seq(t.plan))
        node.put(t.plan, plan)
        counts["plans"] += 1
        last_total[0] = plan.timing_ms.get("total", 0.0)

    deadline = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_diag:
                next_diag = now + cfg.planner.diag_period_s
                node.publish_diag(last_t, {**counts, "cmd_received": cmds.received,
                                           "bad_dropped": states.bad + cmds.bad,
                                           "total_ms": last_total[0], "mode": cfg.planner.mode})
            if lockstep:
                st = states.get(timeout=0.05)
                if st is None or st.t_ns % period_ns != 0 or st.t_ns < last_t:
                    continue
                last_t = st.t_ns
                publish(st)
            else:
                delay = deadline - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                    continue
                deadline += period_s
                items = states.drain()
                if items:
                    counts["states_skipped"] += len(items) - 1
                    st = items[-1]
                    last_t = st.t_ns
                    publish(st)
                if time.monotonic() > deadline:      # the tick overran its period
                    counts["overruns"] += 1
                    deadline = time.monotonic()       # degrade to a lower rate, no burst
        return 0
    finally:
        node.close()


def add_args(ap: argparse.ArgumentParser) -> None:
    pass
