"""planner node: solves a plan from the state, publishes it with its timing.

realtime: ticks at ``planner.rate_hz`` of wall time with absolute deadlines (overruns counted; a
tick that overruns its period starts the next one at once, so a slow planner degrades to a lower
rate without a burst), each from the newest state. lockstep: one plan from every state whose t is
a multiple of the planner period, in order (the interpolator and motor_sim wait for it).

A state at or before the newest one is skipped (``states_old``); a stream of states running below
the newest time is a restarted motor_sim (sim time went back): the planner is rebuilt (no warm
start or gait from the old clock) and the velocity command in force carries over from t = 0
(``clock_resets``). A restarted planner needs no resync: every plan is solved from the current
state.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time

from shared.config import StackConfig, lockstep_period_ns
from shared.faults import ClockWatch
from shared.messages import State, VelocityCommand
from shared.service import add_qp_option
from shared.transport import Node
from services.planner.core import CommandBook, make_planner

log = logging.getLogger(__name__)


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "planner", remap=getattr(args, "remap", ()))
    t = node.topics
    states = node.inbox(t.state, State.decode)
    cmds = node.inbox(t.cmd_velocity, VelocityCommand.decode)
    delay_s = cfg.lockstep.delay_s if cfg.mode == "lockstep" else None   # None: estimated (realtime)
    planner = make_planner(cfg.planner, delay_s)
    book = CommandBook(VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0,
                                       height=cfg.commands.default_height))
    lockstep = cfg.mode == "lockstep"
    period_ns = lockstep_period_ns(cfg) if lockstep else int(round(1e9 / cfg.planner.rate_hz))
    period_s = period_ns * 1e-9
    clock = ClockWatch()
    counts = {"plans": 0, "overruns": 0, "states_skipped": 0, "states_old": 0, "clock_resets": 0}
    last_total = [0.0]
    last_t = 0
    rate = {"plans": 0, "wall": time.monotonic(), "hz": 0.0}
    next_diag = 0.0
    node.announce()
    log.info("planner up (%s, %s mode, %.0f Hz)", cfg.mode, cfg.planner.mode, cfg.planner.rate_hz)
    if hasattr(planner, "size"):
        log.info("NMPC N=%d, QP backend %s: %s; derivatives %s", planner.n, planner.backend.name, planner.size,
                 f"compiled in {planner.compile_s:.1f} s" if planner.compile_s else "from the cache")

    def publish(st: State) -> None:
        for c in cmds.drain():
            book.add(c, st.t_ns)
        plan = planner.plan(st, book.at(st.t_ns))
        plan = dataclasses.replace(plan, seq=node.next_seq(t.plan))
        if stop.is_set():          # stopping: publish nothing more to peers that may be going away
            return
        node.put(t.plan, plan)
        counts["plans"] += 1
        last_total[0] = plan.timing_ms.get("total", 0.0)

    def reset_clock(st: State) -> None:
        nonlocal planner, book
        counts["clock_resets"] += 1
        log.warning("simulated time went back from %.3f s to %.3f s (motor_sim restarted?): "
                    "planner rebuilt", last_t * 1e-9, st.t_ns * 1e-9)
        for c in cmds.drain():
            book.add(c, last_t)
        current = book.at(last_t)
        book = CommandBook(dataclasses.replace(current, t_apply_ns=0))
        planner = make_planner(cfg.planner, delay_s)

    def usable(items: list[State]) -> State | None:
        """The newest state of ``items`` that is not old (handling a clock reset on the way)."""
        out, n_old, n_skipped = clock.newest_usable(items, reset_clock)
        counts["states_old"] += n_old
        counts["states_skipped"] += n_skipped
        return out

    def figures() -> dict:
        now = time.monotonic()
        if now - rate["wall"] >= 1.0:
            rate["hz"] = (counts["plans"] - rate["plans"]) / (now - rate["wall"])
            rate["plans"], rate["wall"] = counts["plans"], now
        return {**counts, "cmd_received": cmds.received, "bad_dropped": states.bad + cmds.bad,
                "total_ms": last_total[0], "rate_hz": rate["hz"], "mode": cfg.planner.mode,
                **getattr(planner, "stats", {})}

    deadline = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_diag:
                next_diag = now + cfg.planner.diag_period_s
                node.publish_diag(last_t, figures())
            if lockstep:
                st = states.get(timeout=0.05)
                if st is None or usable([st]) is None:
                    continue
                last_t = st.t_ns
                if st.t_ns % period_ns == 0:
                    publish(st)
            else:
                delay = deadline - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                    continue
                deadline += period_s
                items = states.drain()
                if items:
                    st = usable(items)
                    if st is not None:
                        last_t = st.t_ns
                        publish(st)
                if time.monotonic() > deadline:      # the tick overran its period
                    counts["overruns"] += 1
                    deadline = time.monotonic()       # degrade to a lower rate, no burst
        log.info("planner stopped at t = %.3f s: %s", last_t * 1e-9, figures())
        return 0
    finally:
        node.close()


def add_args(ap: argparse.ArgumentParser) -> None:
    add_qp_option(ap)
    ap.add_argument("--remap", action="append", default=[], metavar="NAME=KEY",
                    help="subscribe to KEY instead of the stack key NAME (state, cmd/velocity), "
                         "e.g. state=faults/humanoid/state behind a fault shim (repeatable)")
