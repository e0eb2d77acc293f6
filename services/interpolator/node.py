"""interpolator node: one setpoint per state (1 kHz), from the newest usable plan.

The state stream is the clock. realtime: the newest state is served and the newest plan is used as
soon as it arrives. lockstep: every state is served in order, and the plan solved from
t0 = the latest planner tick with t0 + delay <= t must be in hand first (a LockstepTimeout otherwise).

Faults (counted in the diag): a state at or before the newest one is skipped (``states_old``); a
stream of states running below the newest time is a restarted motor_sim (sim time went back): the
plan selector starts over (``clock_resets``); a wall-clock pause of the states longer than
``STATE_GAP_S`` in realtime is a gap (``state_gaps``, ``state_gap_max_s``). Plans: a duplicate of
the newest one (``plans_duplicate``), one older than the held plan (``plans_rejected_old``), one
already past its horizon on arrival (``plans_expired``), one from more than a horizon after the
newest state (``plans_future``: from a clock that has since gone back; at a clock reset every
queued plan from after the new time counts so) is dropped; a late plan still inside its horizon is
used, evaluated at t - t0 as always.
"""
from __future__ import annotations

import argparse
import logging
import threading
import time

from shared.config import StackConfig, lockstep_period_ns
from shared.errors import LockstepTimeout
from shared.faults import ClockWatch, order_key
from shared.messages import Plan, Setpoint, State
from shared.transport import Node
from services.interpolator.core import Interpolator, PlanSelector
from services.interpolator.hold import make_hold

log = logging.getLogger(__name__)
STATE_GAP_S = 0.1       #: realtime: states pausing longer than this (wall clock) count as a gap [s]


def required_plan_t0(t_ns: int, period_ns: int, delay_ns: int) -> int | None:
    """Lockstep: t0 of the plan that must be usable at ``t_ns`` (None before the first one is)."""
    if t_ns < delay_ns:
        return None
    return ((t_ns - delay_ns) // period_ns) * period_ns


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "interpolator", remap=getattr(args, "remap", ()))
    t = node.topics
    states = node.inbox(t.state, State.decode)
    plans = node.inbox(t.plan, Plan.decode)
    lockstep = cfg.mode == "lockstep"
    delay_ns = int(round(cfg.lockstep.delay_s * 1e9)) if lockstep else 0
    period_ns = lockstep_period_ns(cfg) if lockstep else int(round(1e9 / cfg.planner.rate_hz))
    selector = PlanSelector(delay_ns)
    rejected_before = 0                      # plans_rejected_old of the selectors before a reset
    last_key = None                          # (t0, seq) of the newest plan taken
    core = Interpolator(cfg.interpolator, cfg.motor_sim.kp, cfg.motor_sim.kd, hold=make_hold(cfg))
    clock = ClockWatch()
    counts = {"states_skipped": 0, "states_old": 0, "clock_resets": 0, "state_gaps": 0,
              "state_gap_max_s": 0.0, "plans_duplicate": 0, "plans_expired": 0, "plans_future": 0}
    last_t = -1
    last_state_wall = None
    next_diag = 0.0
    node.announce()
    log.info("interpolator up (%s)", cfg.mode)

    def figures() -> dict:
        return {"ticks": core.ticks, "fallback_ticks": core.fallback_ticks,
                "plans_received": plans.received,
                "plans_rejected_old": rejected_before + selector.rejected_old,
                "bad_dropped": states.bad + plans.bad, **counts,
                "fallback": bool(core.ticks and last_fallback[0]), "mode": last_mode[0],
                "hold_ticks": core.hold_ticks,
                "hold_entries": core.hold.entries if core.hold is not None else 0}

    def diag(t_ns: int) -> None:
        node.publish_diag(t_ns, figures())

    def add_plan(p: Plan) -> None:
        nonlocal last_key
        key = order_key(p)
        if key == last_key:
            counts["plans_duplicate"] += 1
        elif last_t >= 0 and (last_t - p.t_ns) * 1e-9 > p.horizon_s:
            counts["plans_expired"] += 1        # would never be usable: keep the held plan
        elif last_t >= 0 and (p.t_ns - last_t) * 1e-9 > p.horizon_s:
            counts["plans_future"] += 1         # from an old clock: would block the new plans
        elif selector.add(p):
            last_key = key

    def reset_clock(st: State) -> None:
        nonlocal last_t, selector, rejected_before, last_key
        counts["clock_resets"] += 1
        log.warning("simulated time went back from %.3f s to %.3f s (motor_sim restarted?): "
                    "plan selector reset", last_t * 1e-9, st.t_ns * 1e-9)
        rejected_before += selector.rejected_old
        selector = PlanSelector(delay_ns)
        last_key = None
        last_t = st.t_ns
        for p in plans.drain():                 # queued while no state came: the old clock's
            if p.t_ns > st.t_ns:
                counts["plans_future"] += 1
            else:
                add_plan(p)

    last_fallback = [True]
    last_mode = ["none"]
    try:
        while not stop.is_set():
            if time.monotonic() >= next_diag:
                next_diag = time.monotonic() + cfg.interpolator.diag_period_s
                diag(max(last_t, 0))
            first = states.get(timeout=0.05)
            if first is None:
                continue
            batch = [first] if lockstep else [first] + states.drain()
            now = time.monotonic()
            if not lockstep and last_state_wall is not None and now - last_state_wall > STATE_GAP_S:
                counts["state_gaps"] += 1
                counts["state_gap_max_s"] = max(counts["state_gap_max_s"], now - last_state_wall)
                log.warning("no state for %.2f s", now - last_state_wall)
            last_state_wall = now
            st, n_old, n_skipped = clock.newest_usable(batch, reset_clock)
            counts["states_old"] += n_old
            counts["states_skipped"] += n_skipped
            if st is None:
                continue
            last_t = st.t_ns
            for p in plans.drain():
                add_plan(p)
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
                        add_plan(p)
            s = core.sample(selector.select(st.t_ns), st.t_ns, st)
            last_fallback[0] = s.fallback
            if s.mode != last_mode[0]:
                log.info("setpoints: %s -> %s at t = %.3f s", last_mode[0], s.mode, st.t_ns * 1e-9)
                last_mode[0] = s.mode
            node.put(t.setpoint, Setpoint(seq=node.next_seq(t.setpoint), t_ns=s.t_ns,
                                          plan_seq=s.plan_seq, fallback=s.fallback, q_des=s.q_des,
                                          qd_des=s.qd_des, tau_ff=s.tau_ff, kp=s.kp, kd=s.kd))
        diag(max(last_t, 0))
        log.info("interpolator stopped at t = %.3f s: %s", max(last_t, 0) * 1e-9, figures())
        return 0
    finally:
        node.close()


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--remap", action="append", default=[], metavar="NAME=KEY",
                    help="subscribe to KEY instead of the stack key NAME (state, plan), e.g. "
                         "plan=faults/humanoid/plan behind a fault shim (repeatable)")
