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
from services.motor_sim.plant import Plant
from services.planner.core import CommandBook, make_planner
from wbmpc.summary import Trace

log = logging.getLogger(__name__)


def run_inproc(cfg: StackConfig, events: tuple, duration_s: float,
               on_message: Callable[[object], None] | None = None,
               progress: Callable[[float], None] | None = None,
               planner_out: dict | None = None,
               on_planner: Callable[[object], None] | None = None) -> Trace:
    """Run ``duration_s`` of simulated time; ``events`` = ((t_s, VelocityCommand | Push), ...).

    ``planner_out``, if given, receives the planner's problem size under "size" (NMPC only);
    ``on_planner(planner)`` is called once before the first tick (e.g. to record its QPs)."""
    plant = Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance))
    planner = make_planner(cfg.planner, cfg.lockstep.delay_s)
    if planner_out is not None and hasattr(planner, "size"):
        planner_out["size"] = planner.size
    if on_planner is not None:
        on_planner(planner)
    book = CommandBook(VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0,
                                       height=cfg.commands.default_height))
    delay_ns = int(round(cfg.lockstep.delay_s * 1e9))
    period_ns = lockstep_period_ns(cfg)
    selector = PlanSelector(delay_ns)
    interp = Interpolator(cfg.interpolator, cfg.motor_sim.kp, cfg.motor_sim.kd)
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
        if st.t_ns % period_ns == 0:
            plan = dataclasses.replace(planner.plan(st, book.at(st.t_ns)), seq=seq_plan)
            seq_plan += 1
            plan = Plan.decode(plan.encode())
            selector.add(plan)
            trace.add_plan(plan)
            if on_message:
                on_message(plan)
        s = interp.sample(selector.select(st.t_ns), st.t_ns)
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
    trace.realtime_factor = plant.t_ns * 1e-9 / wall if wall > 0 else 0.0
    return trace
