"""The rows the blueprint's views need beyond the messages themselves, logged through the writer.

:class:`ViewRows` is owned by a :class:`services.recorder.writer.RecordingWriter`; each message
handler of the writer calls it with the message and its run time (:class:`EpisodeClock`, see
``derived.py``), and it logs, with the writer's buffers (one chunk per entity per flush):

- the velocity command in force every ``HOLD_REPEAT_S`` (held as steps over the whole run);
- measured joint positions and setpoints per limb (``/joints/<limb>/{q,q_des}``, a series per joint);
- the contact schedule per foot (``/contact/<foot>``: StateChange lanes) and the swing phase;
- the episode, the interpolator's mode, the plans' knot spacing (the coarse NMPC's for slow ticks:
  ``planner.coarse``) and up/fell as lanes (``/modes/*``), and events (a new episode, a fall);
- the planner's rate and period from the plans, margins per unit, residuals as log10;
- the self-collision distances per group: measured on the logged poses (the model's collision
  sites, what motor_sim measures) and the plans' smallest predicted ones (``/collision/*``);
- per service: CPU, the problems per second, every counter as a rate (``/health/*``, ``/rates/*``).
"""
from __future__ import annotations

import numpy as np
import rerun as rr

from shared.messages import Diag, Plan, Setpoint, State, VelocityCommand
from shared.robot.layout import FEET

from services.recorder import blueprint as bp
from services.recorder.derived import (LIMB_JOINTS, LIMBS, ContactSchedule, DiagRates, EpisodeClock,
                                       HeldCommand, PlanRate, log10_residuals, margins_by_unit,
                                       planned_distances)
from shared.robot.collision import SiteDistances

TIMELINE = "sim_time"


def _ns(t_ns: int):
    return np.timedelta64(int(t_ns), "ns")


class ViewRows:
    """Derived rows of one recording; ``writer`` provides ``rec``, ``_scalar``, ``_series`` and
    ``_groups`` (see ``writer.py``)."""

    def __init__(self, writer):
        self.w = writer
        self.clock = EpisodeClock()
        self.held = HeldCommand()
        self.schedule = ContactSchedule()
        self.plan_rate = PlanRate()
        self.rates = DiagRates()
        self._fell = False
        self._modes: dict[str, str] = {}
        self._limbs = [(np.array(idx), bp.LIMB_Q[limb], bp.LIMB_Q_DES[limb]) for limb, idx in LIMBS.items()]
        from services.recorder.writer import _SeriesGroup        # the writer's series groups
        for limb in LIMBS:
            for path, suffix in ((bp.LIMB_Q[limb], ""), (bp.LIMB_Q_DES[limb], " setpoint")):
                writer._groups[path] = _SeriesGroup(path, [n + suffix for n in LIMB_JOINTS[limb]])
        writer._groups[bp.SWING_PHASE] = _SeriesGroup(bp.SWING_PHASE, [f"{f} swing phase" for f in FEET])
        self._distances = SiteDistances(writer.model)

    # ------------------------------------------------------------------ helpers
    def _text(self, path: str, t_ns: int, text: str, level: str = "INFO") -> None:
        self.w.rec.set_time(TIMELINE, duration=_ns(t_ns))
        self.w.rec.log(path, rr.TextLog(text, level=level))

    def _lane(self, path: str, t_ns: int, state: str) -> None:
        if self._modes.get(path) == state:
            return
        self._modes[path] = state
        self.w.rec.set_time(TIMELINE, duration=_ns(t_ns))
        self.w.rec.log(path, rr.StateChange(state=[state]))

    def _schedule(self, settled) -> None:
        changes, phases = settled
        for t, foot, state in changes:
            self.w.rec.set_time(TIMELINE, duration=_ns(t))
            self.w.rec.log(bp.CONTACT[foot], rr.StateChange(state=[state]))
        for t, row in phases:
            self.w._series(bp.SWING_PHASE, t, row)

    def _command(self, t_ns: int, values) -> None:
        for k, x in zip(("vx", "vy", "wz", "height"), values):
            self.w._scalar(bp.COMMAND[k], t_ns, x)

    # ------------------------------------------------------------------ per message
    def state(self, s: State) -> tuple[int, bool]:
        """Run time of ``s`` and whether it starts a new episode (the episode lane and events)."""
        last_run = None if self.clock.last_state_ns is None else self.clock.offset_ns + self.clock.last_state_ns
        t, new = self.clock.state(s.t_ns)
        if new or last_run is None:
            if new:
                self._schedule(self.schedule.finish(last_run))
                self._fell = False
                self._text(bp.EVENTS["episode"], t, f"episode {self.clock.episode} starts (the stack's clock "
                           f"restarted: a reset or a restarted motor_sim)")
            self._lane(bp.MODES["episode"], t, f"episode {self.clock.episode}")
        fell = bool(s.fell)
        self._lane(bp.MODES["robot"], t, "fell" if fell else "up")
        if fell and not self._fell:
            self._text(bp.EVENTS["fall"], t, f"fell at {s.t_ns * 1e-9:.3f} s of episode {self.clock.episode} "
                       f"(torso height {float(s.q[2]):.3f} m)", level="WARN")
        self._fell = fell
        held = self.held.due(t)
        if held is not None:
            self._command(t, held)
        return t, new

    def posed(self, t_ns: int, s: State) -> None:
        """Joint positions of a state whose body poses were logged."""
        qj = np.asarray(s.q[7:], dtype=float)
        for idx, path, _ in self._limbs:
            self.w._series(path, t_ns, qj[idx].tolist())

    def collision(self, t_ns: int, d) -> None:
        """The plant's self-collision distances per group at the pose in MuJoCo data ``d``."""
        self.w._series(bp.COLLISION_MEASURED, t_ns, self._distances.by_group(d))

    def setpoint(self, t_ns: int, sp: Setpoint) -> None:
        q = np.asarray(sp.q_des, dtype=float)
        for idx, _, path in self._limbs:
            self.w._series(path, t_ns, q[idx].tolist())

    def plan(self, t_ns: int, p: Plan) -> None:
        offset = t_ns - p.t_ns
        t_start = (p.t_start_ns if p.t_start_ns >= 0 else p.t_ns) + offset
        self._schedule(self.schedule.plan(t_start, p.knots_s, p.contact))
        n = len(p.knots_s) - 1
        spacing = "static" if p.mode == "static" or n < 1 else f"dt {1e3 * float(p.knots_s[-1]) / n:.0f} ms"
        self._lane(bp.MODES["planner"], t_ns, spacing)
        total = p.timing_ms.get("total")
        if total is not None:
            self.w._scalar(bp.PLANNER_TICK, t_ns, float(total))
        rate = self.plan_rate.update(t_ns, p.seq)
        if rate is not None:
            self.w._scalar(bp.PLANNER_RATE, t_ns, rate[0])
            self.w._scalar(bp.PLANNER_PERIOD, t_ns, rate[1])
        for group, values in margins_by_unit(p.margins).items():
            self.w._series(bp.MARGINS[group], t_ns, values)
        planned = planned_distances(p.margins)
        if planned:
            self.w._series(bp.COLLISION_PLANNED, t_ns, planned)
        res = log10_residuals(p.residuals)
        if res:
            self.w._series(bp.RESIDUALS_LOG10, t_ns, res)

    def velocity(self, t_ns: int, c: VelocityCommand) -> None:
        self.held.add(t_ns, (c.vx, c.vy, c.wz, c.height))

    def diag(self, t_ns: int, d: Diag) -> None:
        v = d.values
        cpu = v.get("cpu_cores")
        if isinstance(cpu, (int, float)) and not isinstance(cpu, bool):
            self.w._scalar(bp.cpu_path(d.service), t_ns, float(cpu))
        if d.service == "motor_sim" and isinstance(v.get("realtime_factor"), float):
            self.w._scalar(bp.REALTIME_FACTOR, t_ns, v["realtime_factor"])
        if d.service == "planner" and isinstance(v.get("rate_hz"), float):
            self.w._scalar(bp.PLANNER_RATE_DIAG, t_ns, v["rate_hz"])
        if d.service == "interpolator" and isinstance(v.get("mode"), str):
            self._lane(bp.MODES["interpolator"], t_ns, v["mode"])
        rates = self.rates.update(d.service, t_ns, v)
        if rates:
            self.w._series(bp.rates_path(d.service), t_ns, {f"{k}/s": r for k, r in rates.items()})
            shown = {f"{d.service} {k}/s": rates[k] for k in bp.PROBLEMS.get(d.service, ()) if k in rates}
            if shown:
                self.w._series(bp.problems_path(d.service), t_ns, shown)

    def close(self, t_end_ns: int | None) -> None:
        """The last plan's schedule and the command in force, up to the end of the run."""
        if t_end_ns is None:
            return
        self._schedule(self.schedule.finish(t_end_ns))
        held = self.held.at(t_end_ns)
        if held is not None:
            self._command(t_end_ns, held)
