"""In-process lockstep harness: the services' cores wired without Zenoh, for fast batch runs.

It follows the lockstep semantics of the Zenoh stack step for step (motor_sim publishes the state
at t, the planner solves on planner ticks, a plan from t0 is usable from t0 + delay, the
interpolator serves the setpoint for t, motor_sim steps), so the two give the same trajectory
sample for sample (tests/test_determinism.py). Messages are passed through encode/decode so the
data path is the same as on the wire.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Callable

from shared.config import StackConfig, lockstep_period_ns
from shared.messages import Plan, Push, Setpoint, State, VelocityCommand
from shared.robot.stance import nominal_qpos
from services.interpolator.core import Interpolator, PlanSelector
from services.interpolator.hold import make_hold
from services.motor_sim.plant import Plant
from services.planner.core import CommandBook, make_planner
from wbmpc.summary import Trace

log = logging.getLogger(__name__)


def run_inproc(cfg: StackConfig, events: tuple, duration_s: float,
               on_message: Callable[[object], None] | None = None,
               progress: Callable[[float], None] | None = None,
               planner_out: dict | None = None,
               on_planner: Callable[[object], None] | None = None,
               planner_outage: tuple[float, float | None] | None = None) -> Trace:
    """Run ``duration_s`` of simulated time; ``events`` = ((t_s, VelocityCommand | Push), ...).

    ``planner_outage = (t_stop, t_restart)`` [s]: no plan is published from ``t_stop`` (a killed
    or hung planner) until ``t_restart`` (None: never), when a new planner (fresh process: no warm
    start, no commands) takes over.

    ``planner_out``, if given, receives the planner's problem size under "size" (NMPC only);
    ``on_planner(planner)`` is called once before the first tick (e.g. to record its QPs)."""
    plant = Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance))
    planner = make_planner(cfg.planner, cfg.lockstep.delay_s)
    if planner_out is not None and hasattr(planner, "size"):
        planner_out["size"] = planner.size
    if on_planner is not None:
        on_planner(planner)
    default_cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0,
                                  height=cfg.commands.default_height)
    book = CommandBook(default_cmd)
    delay_ns = int(round(cfg.lockstep.delay_s * 1e9))
    period_ns = lockstep_period_ns(cfg)
    selector = PlanSelector(delay_ns)
    interp = Interpolator(cfg.interpolator, cfg.motor_sim.kp, cfg.motor_sim.kd, hold=make_hold(cfg))
    out_ns = None if planner_outage is None else (
        int(round(planner_outage[0] * 1e9)),
        None if planner_outage[1] is None else int(round(planner_outage[1] * 1e9)))
    for _, ev in events:
        ev = type(ev).decode(ev.encode())
        if isinstance(ev, VelocityCommand):
            book.add(ev, 0)
        elif isinstance(ev, Push):
            plant.add_push(ev.body, ev.force, ev.torque, ev.t_apply_ns, ev.duration_s)
        if on_message:
            on_message(ev)
    trace = Trace()
    end_ns = int(round(duration_s * 1e9))
    seq_state = seq_plan = seq_sp = 0
    wall0 = time.monotonic()
    next_progress = 1.0
    while True:
        st = State(seq=seq_state, t_ns=plant.t_ns, q=plant.qpos, v=plant.qvel, fell=plant.fell)
        seq_state += 1
        st = State.decode(st.encode())
        trace.add_state(st.t_ns, st.q, st.v, st.fell)
        if on_message:
            on_message(st)
        if plant.t_ns >= end_ns:
            break
        if out_ns is not None and st.t_ns == out_ns[1]:       # the restarted planner
            planner = make_planner(cfg.planner, cfg.lockstep.delay_s)
            book = CommandBook(default_cmd)
            for t_ev, ev in events:         # commands sent after the restart reach the new planner
                if isinstance(ev, VelocityCommand) and t_ev * 1e9 >= out_ns[1]:
                    book.add(ev, 0)
        down = out_ns is not None and out_ns[0] <= st.t_ns and (out_ns[1] is None or st.t_ns < out_ns[1])
        if st.t_ns % period_ns == 0 and not down:
            plan = dataclasses.replace(planner.plan(st, book.at(st.t_ns)), seq=seq_plan)
            seq_plan += 1
            plan = Plan.decode(plan.encode())
            selector.add(plan)
            trace.add_plan(plan)
            if on_message:
                on_message(plan)
        s = interp.sample(selector.select(st.t_ns), st.t_ns, st)
        trace.add_setpoint(s)
        sp = Setpoint(seq=seq_sp, t_ns=s.t_ns, plan_seq=s.plan_seq, fallback=s.fallback,
                      q_des=s.q_des, qd_des=s.qd_des, tau_ff=s.tau_ff, kp=s.kp, kd=s.kd)
        seq_sp += 1
        sp = Setpoint.decode(sp.encode())
        if on_message:
            on_message(sp)
        plant.set_setpoint(sp.q_des, sp.qd_des, sp.tau_ff, sp.kp, sp.kd)
        plant.step_tick()
        if progress and time.monotonic() - wall0 >= next_progress:
            next_progress += 1.0
            progress(plant.t_ns * 1e-9)
    wall = time.monotonic() - wall0
    trace.fallback_ticks = interp.fallback_ticks
    trace.hold_ticks = interp.hold_ticks
    trace.realtime_factor = plant.t_ns * 1e-9 / wall if wall > 0 else 0.0
    return trace
