"""interpolator node: one setpoint per state (1 kHz), from the newest usable plan.

The state stream is the clock. realtime: the newest state is served and the newest plan is used as
soon as it arrives. lockstep: every state is served in order, and the plan solved from
t0 = the latest planner tick with t0 + delay <= t must be in hand first (a LockstepTimeout otherwise).
"""
from __future__ import annotations

import argparse
import logging
import threading
import time

from shared.config import StackConfig
from shared.errors import LockstepTimeout
from shared.messages import Plan, Setpoint, State
from shared.transport import Node
from services.interpolator.core import Interpolator, PlanSelector

log = logging.getLogger(__name__)


def required_plan_t0(t_ns: int, period_ns: int, delay_ns: int) -> int | None:
    """Lockstep: t0 of the plan that must be usable at ``t_ns`` (None before the first one is)."""
    if t_ns < delay_ns:
        return None
    return ((t_ns - delay_ns) // period_ns) * period_ns


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "interpolator")
    t = node.topics
    states = node.inbox(t.state, State.decode)
    plans = node.inbox(t.plan, Plan.decode)
    lockstep = cfg.mode == "lockstep"
    delay_ns = int(round(cfg.lockstep.delay_s * 1e9)) if lockstep else 0
    period_ns = int(round(1e9 / cfg.planner.rate_hz))
    selector = PlanSelector(delay_ns)
    core = Interpolator(cfg.interpolator, cfg.motor_sim.kp, cfg.motor_sim.kd)
    counts = {"states_skipped": 0, "states_old": 0}
    last_t = -1
    next_diag = 0.0
    node.announce()
    log.info("interpolator up (%s)", cfg.mode)

    def diag(t_ns: int) -> None:
        node.publish_diag(t_ns, {
            "ticks": core.ticks, "fallback_ticks": core.fallback_ticks,
            "plans_received": plans.received, "plans_rejected_old": selector.rejected_old,
            "bad_dropped": states.bad + plans.bad, **counts,
            "fallback": bool(core.ticks and last_fallback[0])})

    last_fallback = [True]
    try:
        while not stop.is_set():
            if time.monotonic() >= next_diag:
                next_diag = time.monotonic() + cfg.interpolator.diag_period_s
                diag(max(last_t, 0))
            st = states.get(timeout=0.05)
            if st is None:
                continue
            if not lockstep:
                newer = states.drain()
                if newer:
                    counts["states_skipped"] += len(newer)
                    st = newer[-1]
            if st.t_ns <= last_t:
                counts["states_old"] += 1
                continue
            last_t = st.t_ns
            for p in plans.drain():
                selector.add(p)
            if lockstep:
                need = required_plan_t0(st.t_ns, period_ns, delay_ns)
                if need is not None and (selector.newest_t0() is None or selector.newest_t0() < need):
                    deadline = time.monotonic() + cfg.lockstep.timeout_s
                    while selector.newest_t0() is None or selector.newest_t0() < need:
                        p = plans.get(timeout=max(0.0, deadline - time.monotonic()))
                        if p is None:
                            raise LockstepTimeout(
                                f"interpolator: no plan for t0 = {need * 1e-9:.3f} s within "
                                f"{cfg.lockstep.timeout_s} s (is the planner running?)")
                        selector.add(p)
            s = core.sample(selector.select(st.t_ns), st.t_ns)
            last_fallback[0] = s.fallback
            node.put(t.setpoint, Setpoint(seq=node.next_seq(t.setpoint), t_ns=s.t_ns,
                                          plan_seq=s.plan_seq, fallback=s.fallback, q_des=s.q_des,
                                          qd_des=s.qd_des, tau_ff=s.tau_ff, kp=s.kp, kd=s.kd))
        diag(max(last_t, 0))
        return 0
    finally:
        node.close()


def add_args(ap: argparse.ArgumentParser) -> None:
    pass
