"""motor_sim node: setpoint, push and control inboxes -> MotorSimStep -> state (services/motor_sim/step.py).

With ``--wait-start`` (always in lockstep) the clock starts on a "start" control message; "stop"
ends the run. The state is published every tick in lockstep, every ``interpolator.window_every_ticks``
ticks in realtime with windows (``shared.config.state_every_ticks``: one state per setpoint window,
the interpolator's clock). realtime: 1 ms ticks on the shared ticker, once a first plan came for the initial
state (sent again every second; after ``lockstep.timeout_s`` the clock starts anyway), in batches of
``shared.config.wakeup_ticks`` (``motor_sim.realtime_batch``: the ticks of one window period back to
back, then the state and a sleep to the next deadline, ``wakeups`` in the diag; each tick drains the
inboxes, so what came during a batch is taken from its next tick). lockstep:
the tick at t waits up to ``lockstep.timeout_s`` for the setpoint for t. A "reset" control
message (``wbmpc reset``, realtime only) starts a new episode (MotorSimStep.reset: the nominal
stance, t = 0), held at t = 0 until a plan for it came, like the start.
"""
from __future__ import annotations

import argparse
import logging
import threading
import time

from shared.config import StackConfig, state_every_ticks, wakeup_ticks
from shared.errors import LockstepTimeout
from shared.errors import MessageError
from shared.messages import Control, Plan, Push, Setpoint
from shared.ticker import Every, Ticker
from shared.transport import Node
from shared.service import freeze_gc
from services.motor_sim.step import MotorSimStep

log = logging.getLogger(__name__)


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    node = Node(cfg.transport, "motor_sim", remap=getattr(args, "remap", ()))
    t = node.topics
    step = MotorSimStep(cfg, cpu_clock=time.thread_time)      # (the physics' CPU time in its diag)
    timeout, diag_due = cfg.lockstep.timeout_s, Every(cfg.motor_sim.diag_period_s)
    # realtime: the setpoints wait in a Zenoh ring and are decoded when the tick drains them (no
    # Python thread woken per message); lockstep: each tick waits for its setpoint (an event inbox)
    sps = node.inbox(t.setpoint, Setpoint.decode, ring=None if step.lockstep else 64)
    pushes, ctl = node.inbox(t.cmd_push, Push.decode), node.inbox(t.control, Control.decode)
    batch = wakeup_ticks(cfg)                      # plant ticks per wake-up (realtime)
    def new_ticker() -> Ticker:                     # one deadline per wake-up
        return Ticker(step.period_s * batch)

    ticker, wall0, wall1, done = new_ticker(), None, None, False   # wall1: when the clock stopped
    every = state_every_ticks(cfg)
    tick_ns = step.plant.io_dt_ns * every          # a state at each multiple of this

    def put_state() -> None:                       # the state of this time, if due and not yet sent
        if step.state_t != step.t_ns and step.t_ns % tick_ns == 0:
            node.put(t.state, step.state())

    def diag(force: bool = False) -> None:
        if diag_due() or force:
            # the real-time factor over the time the clock ran: frozen once the run is done, so that
            # the final figures read after the end do not decay with the wall time since
            wall = (time.monotonic() if wall1 is None else wall1) - wall0 if wall0 is not None else 0.0
            f = step.figures()
            node.publish_diag(step.t_ns, {
                **f, "overruns": ticker.overruns, "done": done, "started": wall0 is not None,
                "realtime_factor": f["run_sim_time_s"] / wall if wall > 0 else 0.0, "wakeups": ticker.ticks,
                "ticks_per_wakeup": batch,
                "bad_dropped": sps.bad + pushes.bad + ctl.bad})

    node.announce()
    frozen = freeze_gc()
    log.info("motor_sim up (%s), %d physics steps per tick; garbage collector: %d set-up objects frozen",
             cfg.mode, step.plant.substeps, frozen)
    try:
        while (args.wait_start or step.lockstep) and not stop.is_set():      # the start handshake
            diag()
            if (msg := ctl.get(timeout=0.1)) is not None and msg.action == "start":
                step.end_ns = int(round(msg.duration_s * 1e9))
                break
        def hold_for_plan() -> None:                          # realtime: hold t = 0 until a first plan
            # the plans only matter at a (re)start: subscribed while waiting for one, not while
            # the episode runs (Zenoh would deliver every plan to this session for nothing)
            plans = node.inbox(t.plan, lambda b: b, ring=2)
            try:
                deadline = time.monotonic() + timeout
                while not stop.is_set():
                    node.put(t.state, step.state())
                    if (raw := plans.get(timeout=1.0)) is not None and _plan_t_ns(raw) <= step.t_ns:
                        break                                 # (after a reset: not the old clock's)
                    if time.monotonic() > deadline:
                        log.warning("no plan within %.1f s: starting the clock without one", timeout)
                        break
                    diag()
            finally:
                node.unsubscribe(plans)

        if not step.lockstep:
            hold_for_plan()
        wall0, ticker = time.monotonic(), new_ticker()
        while not stop.is_set():
            put_state()                                   # (the realtime start sent t = 0)
            if step.finished:
                break
            if step.lockstep and (sp := sps.wait_for(lambda s: s.t_ns >= step.t_ns, timeout)) is None:
                raise LockstepTimeout(f"motor_sim: no setpoint for t = {step.t_ns * 1e-9:.3f} s "
                                      f"within {timeout} s (is the interpolator running?)")
            actions = [c.action for c in ctl.drain()]
            if "stop" in actions:
                stop.set()
            elif "reset" in actions and step.lockstep:
                log.warning("reset ignored: a lockstep run is reset by starting it again")
            elif "reset" in actions:
                step.reset()
                step.notes.log_to(log)
                sps.drain(), pushes.drain()
                hold_for_plan()
                ticker = new_ticker()
                diag(force=True)
                continue
            step.tick([sp] if step.lockstep else sps.drain(), pushes.drain())
            step.notes.log_to(log)
            diag()
            if not step.lockstep and step.plant.ticks % batch == 0:   # a batch done: its state, then sleep
                put_state()
                ticker.wait(stop)
        done, wall1 = True, time.monotonic()
        log.info("motor_sim stopped at t = %.3f s (fell: %s): %s", step.t_ns * 1e-9, step.plant.fell,
                 {**step.counts, "overruns": ticker.overruns})
        while not stop.wait(0.05):                           # answer with the final figures until stopped
            diag()
        diag(force=True)
        return 0
    finally:
        node.close()


def _plan_t_ns(raw: bytes) -> float:
    try:
        return Plan.decode(raw).t_ns
    except MessageError:
        return float("inf")
