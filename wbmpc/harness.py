"""In-process lockstep harness: the services' step objects wired without Zenoh, for fast batch runs.

The same blocks as the Zenoh stack (services/*/step.py), wired as a diagram with the lockstep
semantics, one 1 ms tick at a time::

    MotorSimStep --state--> PlannerStep --plan--> InterpolatorStep --setpoint--> MotorSimStep
         |                                              ^
         +--------------------state---------------------+

Each message goes through encode/decode, as on the wire, so the harness and the Zenoh lockstep
run give the same trajectory sample for sample (tests/test_determinism.py): the only thing the
Zenoh stack adds is the waiting (the interpolator for its plan, motor_sim for its setpoint).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Callable

from shared.config import StackConfig
from shared.errors import LockstepTimeout
from shared.messages import Message, Push, VelocityCommand
from services.interpolator.step import InterpolatorStep
from services.motor_sim.step import MotorSimStep
from services.planner.step import PlannerStep
from wbmpc.summary import Trace

log = logging.getLogger(__name__)


def _wire_round_trip(msg: Message) -> Message:
    """The message as a receiver decodes it."""
    return type(msg).decode(msg.encode())


def run_inproc(cfg: StackConfig, events: tuple, duration_s: float,
               on_message: Callable[[object], None] | None = None,
               progress: Callable[[float], None] | None = None,
               planner_out: dict | None = None,
               on_planner: Callable[[object], None] | None = None,
               planner_outage: tuple[float, float | None] | None = None, planner_hangs: bool = False,
               make_planner: Callable[[object], object] | None = None,
               on_plant: Callable[[object], None] | None = None, wire: bool = True) -> Trace:
    """Run ``duration_s`` of simulated time in lockstep (whatever ``cfg.mode`` says); ``events`` =
    ((t_s, VelocityCommand | Push), ...), all delivered before t = 0 as ``wbmpc run`` does.

    ``on_message(msg)`` sees every message (events, states, plans, setpoints) as decoded;
    ``planner_out``, if given, receives the planner's problem size under "size" (NMPC only);
    ``on_planner(planner)`` is called once before the first tick (e.g. to record its QPs);
    ``planner_outage = (t_stop, t_restart)`` [s]: no plan is made from ``t_stop`` (a killed or hung
    planner) until ``t_restart`` (None: never), when a new planner step takes over (a fresh
    process: no warm start; of the events, only the velocity commands from ``t_restart`` on);
    ``planner_hangs``: the same planner goes on at ``t_restart`` instead (a stall, e.g. starved of CPU);
    ``make_planner(planner_cfg)``: builds the planner (``PlannerStep``'s ``make``; e.g. reusing a
    loaded NMPC, ``wbmpc/campaign/worker.py``); ``on_plant(plant)`` is called once before the first tick
    (e.g. to give the plant's model an error: ``Plant.change_model``); ``wire=False`` hands the
    messages over as they are made, without the encode/decode round trip (a quarter of a run's
    CPU; the same trajectory, bit for bit: ``tests/test_campaign.py``)."""
    cfg = dataclasses.replace(cfg, mode="lockstep")
    _wire = _wire_round_trip if wire else (lambda msg: msg)
    sim, planner, interp = MotorSimStep(cfg), PlannerStep(cfg, make=make_planner), InterpolatorStep(cfg)
    if on_plant is not None:
        on_plant(sim.plant)
    if planner_out is not None and hasattr(planner.planner, "size"):
        planner_out["size"] = planner.planner.size
    if on_planner is not None:
        on_planner(planner.planner)
    emit = on_message or (lambda msg: None)
    pushes: list[Push] = []
    for _, ev in events:
        ev = _wire(ev)
        if isinstance(ev, VelocityCommand):
            planner.add_commands([ev])
        elif isinstance(ev, Push):
            pushes.append(ev)
        emit(ev)
    trace = Trace()
    end_ns = int(round(duration_s * 1e9))
    wall0 = time.monotonic()
    next_progress = 1.0
    out = None if planner_outage is None else (
        int(round(planner_outage[0] * 1e9)), None if planner_outage[1] is None else int(round(planner_outage[1] * 1e9)))
    while True:
        st = _wire(sim.state())
        trace.add_state(st.t_ns, st.q, st.v, st.fell)
        emit(st)
        if st.t_ns >= end_ns:
            break
        plans = []
        if out is not None and st.t_ns == out[1] and not planner_hangs:   # the restarted planner
            planner = PlannerStep(cfg)
            planner.add_commands([_wire(ev) for t_ev, ev in events
                                  if isinstance(ev, VelocityCommand) and t_ev * 1e9 >= out[1]])
        down = out is not None and out[0] <= st.t_ns and (out[1] is None or st.t_ns < out[1])
        if not down and (plan := planner.tick([st])) is not None:
            plans.append(plan := _wire(plan))
            trace.add_plan(plan)
            emit(plan)
        interp.take_states([st])
        interp.add_plans(plans)
        gap = out is not None and out[0] <= st.t_ns and (
            out[1] is None or st.t_ns < out[1] + interp.delay_ns + interp.period_ns)   # the outage's plans never come
        if not gap and (need := interp.missing_plan_t0(st.t_ns)) is not None:     # a planner off the period
            raise LockstepTimeout(f"in process: no plan for t0 = {need * 1e-9:.3f} s at t = "
                                  f"{st.t_ns * 1e-9:.3f} s")
        sp = _wire(interp.setpoint(st))
        trace.add_setpoint(sp, interp.core.mode)
        emit(sp)
        sim.tick([sp], pushes)
        pushes = []
        for step in (planner, interp, sim):
            step.notes.log_to(log)
        if progress and time.monotonic() - wall0 >= next_progress:
            next_progress += 1.0
            progress(sim.t_ns * 1e-9)
    wall = time.monotonic() - wall0
    trace.fallback_ticks = interp.core.fallback_ticks
    trace.hold_ticks = interp.core.hold_ticks
    trace.hold_steps = interp.core.hold.steps if interp.core.hold is not None else 0
    trace.ticks_covered = len(trace.sp_mode)          # one setpoint per plant tick in process
    trace.realtime_factor = sim.t_ns * 1e-9 / wall if wall > 0 else 0.0
    return trace
