"""interpolator node: state and plan inboxes -> InterpolatorStep -> setpoint (services/interpolator/step.py).

lockstep: paced by the state stream (motor_sim's clock), one state at a time, after waiting up to
``lockstep.timeout_s`` for the plan it needs (a LockstepTimeout otherwise); one setpoint per state.

realtime, ``interpolator.window_ticks`` > 1: motor_sim publishes its state every
``window_every_ticks`` plant ticks (``shared.config.state_every_ticks``); each state wakes the
interpolator (the newest state: one that came while a window was being made replaces the one
waiting, ``states_overtaken``, so a late window is followed by the newest one, not a backlog),
which takes the plans that came (a Zenoh ring) and sends one message with the setpoints of the
next ``window_ticks`` ticks from that state (InterpolatorStep.window): motor_sim
steps every tick with the setpoint for it although a message only comes every few ticks, and one
Python wake-up and two messages serve several ticks (per message, Zenoh costs ~40 us to send and
~50 us to receive in Python here). The plant's clock paces the windows: a window starts at the tick
of the state it is computed from, one transport and one computation before motor_sim needs it.
With ``window_ticks`` 1: each batch of states that arrived is served at once, one setpoint per state.
"""
from __future__ import annotations

import argparse
import logging
import threading
import time

from shared.config import StackConfig
from shared.errors import LockstepTimeout
from shared.messages import Plan, State
from shared.ticker import Every
from shared.transport import Node
from shared.service import freeze_gc
from services.interpolator.step import InterpolatorStep

log = logging.getLogger(__name__)


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "interpolator", remap=getattr(args, "remap", ()))
    t = node.topics
    step, ic = InterpolatorStep(cfg), cfg.interpolator
    if not step.lockstep and ic.window_ticks > 1:
        return _run_windows(cfg, node, step, stop)
    states, plans = node.inbox(t.state, State.decode), node.inbox(t.plan, Plan.decode)
    timeout, diag_due = cfg.lockstep.timeout_s, Every(cfg.interpolator.diag_period_s)
    io_ns = int(round(cfg.motor_sim.io_dt * 1e9))
    node.announce()
    frozen = freeze_gc()
    log.info("interpolator up (%s); garbage collector: %d set-up objects frozen", cfg.mode, frozen)

    def figures() -> dict:
        return {**step.figures(), "plans_received": plans.received, "bad_dropped": states.bad + plans.bad}

    try:
        while not stop.is_set():
            if diag_due():
                node.publish_diag(max(step.last_t, 0), figures())
            first = states.get(timeout=0.05)
            if first is None:
                continue
            st = step.take_states([first] if step.lockstep else [first] + states.drain(), time.monotonic())
            if st is not None:
                step.add_plans(plans.drain())
                deadline = time.monotonic() + timeout
                while (need := step.missing_plan_t0(st.t_ns)) is not None:
                    p = plans.get(timeout=max(0.0, deadline - time.monotonic()))
                    if p is None:
                        raise LockstepTimeout(f"interpolator: no plan for t0 = {need * 1e-9:.3f} s within "
                                              f"{timeout} s (is the planner running?)")
                    step.add_plans([p])
                node.put(t.setpoint, step.window(st, 1, io_ns))
            step.notes.log_to(log)
        node.publish_diag(max(step.last_t, 0), figures())
        log.info("interpolator stopped at t = %.3f s: %s", max(step.last_t, 0) * 1e-9, figures())
        return 0
    finally:
        node.close()


def _run_windows(cfg: StackConfig, node: Node, step: InterpolatorStep, stop: threading.Event) -> int:
    """realtime with windows (module doc): each state computes its window on a thread that waits
    in Zenoh for the newest state (one wake-up a window); the node's thread publishes the diag and
    the notes."""
    t, ic = node.topics, cfg.interpolator
    plans = node.inbox(t.plan, Plan.decode, ring=8)
    io_ns = int(round(cfg.motor_sim.io_dt * 1e9))
    lock, errors = threading.Lock(), []
    n = {"windows_sent": 0, "states_overtaken": 0, "last_seq": -1}

    def on_state(msg: State) -> None:
        try:
            with lock:
                if n["last_seq"] >= 0 and msg.seq > n["last_seq"] + 1:   # replaced while a window was made
                    n["states_overtaken"] += msg.seq - n["last_seq"] - 1
                n["last_seq"] = msg.seq
                if (st := step.take_states([msg], time.monotonic())) is not None:
                    step.add_plans(plans.drain())
                    node.put(t.setpoint, step.window(st, ic.window_ticks, io_ns))
                    n["windows_sent"] += 1
        except Exception as e:       # on Zenoh's thread: handed to the node's thread, which stops
            errors.append(e)
            stop.set()

    def figures() -> dict:
        return {**step.figures(), "plans_received": plans.received, "bad_dropped": states.bad + plans.bad,
                "windows_sent": n["windows_sent"], "states_overtaken": n["states_overtaken"]}

    # one state every window_every_ticks ticks; the newest only: a window made late (a hold solve, a
    # starved CPU) is followed by the one of the newest state, not by a queue of old ones
    states = node.on_newest(t.state, State.decode, on_state)
    node.announce()
    frozen = freeze_gc()
    log.info("interpolator up (%s): windows of %d ticks, one per state (every %d ticks); garbage "
             "collector: %d set-up objects frozen", cfg.mode, ic.window_ticks, ic.window_every_ticks, frozen)
    try:
        while not stop.wait(ic.diag_period_s):
            with lock:
                node.publish_diag(max(step.last_t, 0), figures())
                step.notes.log_to(log)
        if errors:
            raise errors[0]
        with lock:
            node.publish_diag(max(step.last_t, 0), figures())
            log.info("interpolator stopped at t = %.3f s: %s", max(step.last_t, 0) * 1e-9, figures())
        return 0
    finally:
        node.close()
