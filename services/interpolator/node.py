"""interpolator node: state and plan inboxes -> InterpolatorStep -> setpoint (services/interpolator/step.py).

Paced by the state stream (motor_sim's clock). realtime: each batch of states that arrived is
served at once. lockstep: one state at a time, after waiting up to ``lockstep.timeout_s`` for the
plan it needs (a LockstepTimeout otherwise).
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
from services.interpolator.step import InterpolatorStep

log = logging.getLogger(__name__)


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "interpolator", remap=getattr(args, "remap", ()))
    t = node.topics
    states, plans = node.inbox(t.state, State.decode), node.inbox(t.plan, Plan.decode)
    step = InterpolatorStep(cfg)
    timeout, diag_due = cfg.lockstep.timeout_s, Every(cfg.interpolator.diag_period_s)
    node.announce()
    log.info("interpolator up (%s)", cfg.mode)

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
                node.put(t.setpoint, step.setpoint(st))
            step.notes.log_to(log)
        node.publish_diag(max(step.last_t, 0), figures())
        log.info("interpolator stopped at t = %.3f s: %s", max(step.last_t, 0) * 1e-9, figures())
        return 0
    finally:
        node.close()

