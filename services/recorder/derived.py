"""What the recording's views plot that the messages do not carry as such (pure: numpy only).

The writer (``writer.py``) logs the messages; the blueprint (``blueprint.py``) lays out views of
quantities a roboticist reads, several of which are derived here from a sequence of messages:

- :class:`EpisodeClock`: the run's time. ``wbmpc reset`` (and a restarted motor_sim) starts a new
  episode whose clock restarts at t = 0; on one timeline the episodes would lie on top of each
  other (plots zig-zag back, the 3D view mixes two robots). Every row is logged at the *run* time
  instead: episode k starts where episode k-1 ended (+ 1 ms), so the episodes follow each other on
  the ``sim_time`` timeline and an ``/episode`` lane names them. Messages of the old episode that
  arrive after the reset (a late plan, a diag) are told apart by their time (see :meth:`other`).
- :class:`HeldCommand`: the velocity command in force, re-logged every ``repeat_s`` so that the
  plots show it held over the whole run (stepwise), not as one sample when it was sent.
- :class:`ContactSchedule`: the plans' contact schedule stitched into one timeline per foot
  (stance, heel, toe, swing) and each foot's swing phase (0 at lift-off, 1 at touch-down).
- :class:`PlanRate`: the planner's rate and period from the plans' sequence numbers (exact in
  simulated time, whatever the decimation).
- :class:`DiagRates`: the services' cumulative counters as rates per second of simulated time.
- :func:`margins_by_unit`, :func:`log10_residuals`: plan margins grouped by unit, residuals as
  log10 (the viewer's plots have a linear axis only).
"""
from __future__ import annotations

import bisect
import math

import numpy as np

from shared.robot.collision import PAIR_GROUPS
from shared.robot.layout import CONTACTS, FEET, JOINT_NAMES

EPISODE_GAP_NS = 1_000_000          #: run time between the end of an episode and the next [ns]
LATE_NS = 500_000_000               #: a message this far ahead of its episode's newest state is late
#: (from the episode before) [ns]
HOLD_REPEAT_S = 0.25                #: the held command is re-logged this often [s of sim time]

#: margin name -> (group, unit); unknown names go to ``other``
MARGIN_UNITS = {"friction": ("force", "N"), "normal_force": ("force", "N"),
                "torque": ("torque", "N m"), "joint_position": ("joint_position", "rad"),
                "joint_velocity": ("joint_velocity", "rad/s"), "collision": ("distance", "m"),
                **{f"collision_{g}": ("distance", "m") for g in PAIR_GROUPS}, "cbf": ("cbf", "m/s^2")}
MARGIN_GROUPS = {"force": "N", "torque": "N m", "joint_position": "rad", "joint_velocity": "rad/s",
                 "distance": "m", "cbf": "m/s^2", "other": "plan units"}
#: plan residuals that are no residual (the line search's step length, in [0, 1])
NOT_RESIDUALS = ("alpha",)
#: diag integers that are levels, not counters (no rate)
GAUGES = frozenset({"episode", "segments", "segment_index", "queue_len", "fell", "started", "done",
                    "zenoh_acl", "lockstep"})

#: limb -> joint indices (in JOINT_NAMES order) and the joint names without the side
LIMBS = {limb: [i for i, n in enumerate(JOINT_NAMES) if n.startswith(side) and
                (n.split("_", 1)[1] in part)]
         for limb, side, part in (
             ("left_leg", "left", ("hip_yaw", "hip_abad", "hip_pitch", "knee", "ankle")),
             ("right_leg", "right", ("hip_yaw", "hip_abad", "hip_pitch", "knee", "ankle")),
             ("left_arm", "left", ("shoulder_pitch", "shoulder_abad", "shoulder_yaw", "elbow")),
             ("right_arm", "right", ("shoulder_pitch", "shoulder_abad", "shoulder_yaw", "elbow")))}
LIMB_JOINTS = {limb: [JOINT_NAMES[i].split("_", 1)[1] for i in idx] for limb, idx in LIMBS.items()}
#: foot -> its (heel, toe) columns in CONTACTS order
FOOT_CONTACTS = {f: (CONTACTS.index(f"{f.split('_')[0]}_heel"), CONTACTS.index(f"{f.split('_')[0]}_toe"))
                 for f in FEET}
CONTACT_STATES = ("stance", "heel", "toe", "swing")


class EpisodeClock:
    """Run time [ns] of every message from its own (episode) time.

    :meth:`state` is called with every logged state in order (motor_sim owns the clock): a state
    earlier than the one before starts a new episode. :meth:`other` maps the time of any other
    message: to the current episode unless it is more than ``late_ns`` ahead of the current
    episode's newest state and fits the previous episode (a message sent before the reset that
    arrived after it).
    """

    def __init__(self, late_ns: int = LATE_NS, gap_ns: int = EPISODE_GAP_NS):
        self.late_ns = int(late_ns)
        self.gap_ns = int(gap_ns)
        self.episode = 1                   #: episodes seen so far (1 before any state)
        self.offset_ns = 0                 #: run time of the current episode's t = 0 [ns]
        self.last_state_ns: int | None = None   #: newest state's episode time [ns]
        self._end_ns = 0                   #: latest time of the current episode seen in any message [ns]
        self._prev: tuple[int, int] | None = None   #: (offset, last state time) of the episode before

    def state(self, t_ns: int) -> tuple[int, bool]:
        """(run time of the state at ``t_ns``, True if it starts a new episode)."""
        new = self.last_state_ns is not None and t_ns < self.last_state_ns
        if new:
            # the episode ends at its newest message: the states are decimated, the last ones
            # (and the reset, sent at the stack's newest time) may be later than the last logged state
            end = max(self.last_state_ns, self._end_ns)
            self._prev = (self.offset_ns, end)
            self.offset_ns += end + self.gap_ns
            self.episode += 1
            self._end_ns = 0
        self.last_state_ns = t_ns
        self._end_ns = max(self._end_ns, t_ns)
        return self.offset_ns + t_ns, new

    def other(self, t_ns: int) -> int:
        """Run time of a message (not a state) at episode time ``t_ns``."""
        newest = self.last_state_ns or 0
        if t_ns > newest + self.late_ns:
            if self._prev is not None and t_ns <= self._prev[1] + self.late_ns:
                return self._prev[0] + t_ns
        else:
            self._end_ns = max(self._end_ns, t_ns)
        return self.offset_ns + t_ns

    def offset_of(self, t_ns: int) -> int:
        """The offset :meth:`other` adds to ``t_ns``."""
        return self.other(t_ns) - t_ns


class HeldCommand:
    """The velocity commands by the run time they apply from; :meth:`due` says when to re-log."""

    def __init__(self, repeat_s: float = HOLD_REPEAT_S):
        self.repeat_ns = int(round(repeat_s * 1e9))
        self._t: list[int] = []
        self._values: list[tuple[float, float, float, float]] = []
        self._next_ns: int | None = None
        self._now_ns: int | None = None       # the latest time asked for (the newest state)

    def add(self, t_ns: int, values: tuple[float, float, float, float]) -> None:
        """The command ``values`` (vx, vy, wz, height) applies from run time ``t_ns``."""
        i = bisect.bisect_right(self._t, t_ns)
        self._t.insert(i, t_ns)
        self._values.insert(i, tuple(float(v) for v in values))
        if self._now_ns is not None and t_ns <= self._now_ns + self.repeat_ns:   # applies now: the
            self._next_ns = max(self._next_ns or 0, t_ns + self.repeat_ns)      # writer logs it at t_ns

    def at(self, t_ns: int) -> tuple[float, float, float, float] | None:
        """The command in force at ``t_ns`` (None before the first)."""
        i = bisect.bisect_right(self._t, t_ns)
        return self._values[i - 1] if i else None

    def due(self, t_ns: int) -> tuple[float, float, float, float] | None:
        """The command in force at ``t_ns`` if it is time to log it again, else None."""
        self._now_ns = t_ns
        while len(self._t) > 1 and self._t[1] <= t_ns:       # superseded before now: never asked again
            del self._t[0], self._values[0]
        if self._next_ns is not None and t_ns < self._next_ns:
            return None
        values = self.at(t_ns)
        if values is not None:
            self._next_ns = t_ns + self.repeat_ns
        return values


class ContactSchedule:
    """The plans' contact schedules as one timeline per foot, and each foot's swing phase.

    Plans overlap (each covers the horizon); the schedule of a plan is taken from its first knot
    up to the first knot of the next plan logged, so the stitched timeline is each plan's own
    near-term schedule. :meth:`plan` returns what the previous plan settled:
    ``changes`` [(t_ns, foot, state)] (only when a foot's state changes; ``state`` in
    :data:`CONTACT_STATES`) and ``phases`` [(t_ns, [phase per foot in FEET])].
    """

    def __init__(self):
        self._pending: tuple[np.ndarray, np.ndarray] | None = None   # (knot times [ns], contact)
        self._state = dict.fromkeys(FEET)
        self._liftoff: dict[str, int | None] = dict.fromkeys(FEET)

    @staticmethod
    def foot_state(row: np.ndarray, foot: str) -> str:
        heel, toe = (row[i] > 0.5 for i in FOOT_CONTACTS[foot])
        return "stance" if heel and toe else "heel" if heel else "toe" if toe else "swing"

    def plan(self, t0_ns: int, knots_s: np.ndarray, contact: np.ndarray):
        """Take the plan whose knot 0 is at run time ``t0_ns``; returns (changes, phases) of the
        previous plan up to ``t0_ns``."""
        out = self._settle(t0_ns)
        t = t0_ns + np.round(np.asarray(knots_s, dtype=float) * 1e9).astype(np.int64)
        self._pending = (t, np.asarray(contact))
        return out

    def finish(self, t_end_ns: int):
        """(changes, phases) of the last plan up to ``t_end_ns``; then start over (a new episode)."""
        out = self._settle(t_end_ns)
        self._pending = None
        self._state = dict.fromkeys(FEET)
        self._liftoff = dict.fromkeys(FEET)
        return out

    def _settle(self, t_until_ns: int):
        changes, phases = [], []
        if self._pending is None:
            return changes, phases
        t, contact = self._pending
        n = contact.shape[0]
        states = [[self.foot_state(contact[i], f) for f in FEET] for i in range(n)]
        for i in range(n):
            if t[i] >= t_until_ns and i:
                break
            row = []
            for j, f in enumerate(FEET):
                s = states[i][j]
                if s != self._state[f]:
                    changes.append((int(t[i]), f, s))
                    if s == "swing":
                        self._liftoff[f] = int(t[i])
                    self._state[f] = s
                if s != "swing":
                    row.append(0.0)
                    continue
                lift = self._liftoff[f]
                k = next((m for m in range(i + 1, n) if states[m][j] != "swing"), None)
                down = int(t[k]) if k is not None else int(t[-1])
                row.append(float(np.clip((t[i] - lift) / (down - lift), 0.0, 1.0)) if down > lift else 0.0)
            phases.append((int(t[i]), row))
        return changes, phases


class PlanRate:
    """Planner rate [Hz] and period [ms] between two logged plans (``seq`` counts every plan)."""

    def __init__(self):
        self._last: tuple[int, int] | None = None

    def update(self, t_ns: int, seq: int) -> tuple[float, float] | None:
        last, self._last = self._last, (t_ns, seq)
        if last is None or seq <= last[1] or t_ns <= last[0]:
            return None
        period_s = (t_ns - last[0]) * 1e-9 / (seq - last[1])
        return 1.0 / period_s, period_s * 1e3


class DiagRates:
    """Per service, the rate [1/s of sim time] of every counter (an integer diag value that is
    not a gauge) between two diags; a counter that went back (a restarted service) has none."""

    def __init__(self):
        self._last: dict[str, tuple[int, dict]] = {}

    @staticmethod
    def counters(values: dict) -> dict[str, int]:
        return {k: v for k, v in values.items()
                if isinstance(v, int) and not isinstance(v, bool) and k not in GAUGES}

    def update(self, service: str, t_ns: int, values: dict) -> dict[str, float]:
        now = self.counters(values)
        last = self._last.get(service)
        self._last[service] = (t_ns, now)
        if last is None or t_ns <= last[0]:
            return {}
        dt = (t_ns - last[0]) * 1e-9
        return {k: (v - last[1][k]) / dt for k, v in now.items() if k in last[1] and v >= last[1][k]}


def margins_by_unit(margins: dict) -> dict[str, dict[str, float]]:
    """{group: {name: margin}} with the groups of :data:`MARGIN_GROUPS`."""
    out: dict[str, dict[str, float]] = {}
    for name, value in margins.items():
        group = MARGIN_UNITS.get(name, ("other", ""))[0]
        out.setdefault(group, {})[name] = float(value)
    return out


def planned_distances(margins: dict) -> dict[str, float]:
    """The plan's smallest predicted self-collision distance per measured group (``shared.robot.
    collision.MEASURED_GROUPS``): the sphere groups of the full model, or ``foot_plane`` (the simple
    model's ``collision`` margin); the names as in :meth:`ViewRows.collision`, with " planned"."""
    out = {f"{g} planned": float(margins[f"collision_{g}"]) for g in PAIR_GROUPS if f"collision_{g}" in margins}
    if not out and "collision" in margins:
        out["foot_plane planned"] = float(margins["collision"])
    return out


def log10_residuals(residuals: dict) -> dict[str, float]:
    """{name: log10(value)} of the positive residuals (the step length ``alpha`` is not one)."""
    return {name: math.log10(float(v)) for name, v in residuals.items()
            if name not in NOT_RESIDUALS and math.isfinite(float(v)) and float(v) > 0.0}
