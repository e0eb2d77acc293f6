"""The interpolator step: all of the interpolator's policy on decoded messages (pure).

The state stream is the clock; each served state gives one setpoint, from the newest usable plan
(:class:`~services.interpolator.core.PlanSelector`, evaluated at t - t0), and in realtime also
those of the next ticks (:meth:`InterpolatorStep.window`, ``Setpoint.ahead``). realtime: the newest
state of each batch is served and a plan is used as soon as it arrives. lockstep: every state is
served in order, and the plan solved from t0 = the latest planner tick with t0 + delay <= t must
be in hand first (:meth:`InterpolatorStep.missing_plan_t0`; the shell waits for it).

Faults (counted in :meth:`InterpolatorStep.figures`): a state at or before the newest one is
skipped (``states_old``); a stream of states running below the newest time is a restarted
motor_sim (sim time went back): the plan selector starts over (``clock_resets``); realtime states
pausing longer than ``STATE_GAP_S`` of wall time (given by the shell) are a gap (``state_gaps``,
``state_gap_max_s``). Plans: a duplicate of the newest one (``plans_duplicate``), one older than
the held plan (``plans_rejected_old``), one already past its horizon on arrival
(``plans_expired``), one from more than a horizon after the newest state (``plans_future``: from
a clock that has since gone back; after a clock reset every plan of the next batch from after the
new time counts so) is dropped; a late plan still inside its horizon is used, evaluated at
t - t0 as always.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from shared.config import StackConfig, lockstep_period_ns
from shared.messages import Plan, Setpoint, State
from shared.notes import Notes
from shared.ordering import ClockWatch, order_key
from shared.robot.layout import NJ
from services.interpolator.core import Interpolator, PlanSelector, evaluate_many, plan_table
from services.interpolator.hold import RESUME_AFTER_PLANS, make_hold

STATE_GAP_S = 0.1       #: realtime: states pausing longer than this (wall clock) count as a gap [s]


def required_plan_t0(t_ns: int, period_ns: int, delay_ns: int) -> int | None:
    """Lockstep: t0 of the plan that must be usable at ``t_ns`` (None before the first one is)."""
    if t_ns < delay_ns:
        return None
    return ((t_ns - delay_ns) // period_ns) * period_ns


class InterpolatorStep:
    """States and plans in, one setpoint per served state out; counters for the diag."""

    def __init__(self, cfg: StackConfig):
        self.lockstep = cfg.mode == "lockstep"
        self.delay_ns = int(round(cfg.lockstep.delay_s * 1e9)) if self.lockstep else 0
        self.period_ns = lockstep_period_ns(cfg) if self.lockstep else int(round(1e9 / cfg.planner.rate_hz))
        self.io_ns = int(round(cfg.motor_sim.io_dt * 1e9))
        self.core = Interpolator(cfg.interpolator, cfg.motor_sim.kp, cfg.motor_sim.kd, hold=make_hold(cfg))
        self.selector = PlanSelector(self.delay_ns)
        self.clock = ClockWatch()
        self.counts = {"states_skipped": 0, "states_old": 0, "clock_resets": 0, "state_gaps": 0,
                       "state_gap_max_s": 0.0, "plans_duplicate": 0, "plans_expired": 0,
                       "plans_future": 0}
        self.notes = Notes()
        self.last_t = -1                 #: newest state time served [ns] (-1 before the first)
        self.covered_until = -1          #: the newest tick a setpoint was sent for [ns]
        self.ticks_covered = 0           #: ticks a setpoint was sent for (each counted once)
        self._tables: list = []             # [(plan, plan_table(plan))] of the fast window path
        self.seq = 0                     #: seq of the next setpoint
        self.fallback = True             #: the last setpoint was the fallback
        self._rejected_before = 0        # plans_rejected_old of the selectors before a reset
        self._last_key: tuple[int, int] | None = None   # (t0, seq) of the newest plan taken
        self._last_wall: float | None = None
        self._reset_t: int | None = None                 # a clock reset at this time, plans not yet seen
        self._episode_from = (0, 0)      # (ticks, fallback_ticks) when the clock last went back

    # ------------------------------------------------------------------ inputs
    def take_states(self, states: Sequence[State], wall_s: float | None = None) -> State | None:
        """The state to serve from a batch (arrival order), or None if none is new. ``wall_s``:
        the batch's arrival [s of wall time] (realtime gap detection; None: not measured)."""
        if not self.lockstep and wall_s is not None:
            gap = None if self._last_wall is None else wall_s - self._last_wall
            if gap is not None and gap > STATE_GAP_S:
                self.counts["state_gaps"] += 1
                self.counts["state_gap_max_s"] = max(self.counts["state_gap_max_s"], gap)
                self.notes.warning(f"no state for {gap:.2f} s")
            self._last_wall = wall_s
        st, n_old, n_skipped = self.clock.newest_usable(states, self._reset)
        self.counts["states_old"] += n_old
        self.counts["states_skipped"] += n_skipped
        if st is not None:
            self.last_t = st.t_ns
        return st

    def add_plans(self, plans: Iterable[Plan]) -> None:
        """Plan acceptance (module doc). The first batch after a clock reset is what was queued
        meanwhile: a plan from after the reset time there is the old clock's."""
        reset_t, self._reset_t = self._reset_t, None
        for p in plans:
            if reset_t is not None and p.t_ns > reset_t:
                self.counts["plans_future"] += 1
            else:
                self._add(p)

    def _add(self, p: Plan) -> None:
        key = order_key(p)
        if key == self._last_key:
            self.counts["plans_duplicate"] += 1
        elif self.last_t >= 0 and (self.last_t - p.t_ns) * 1e-9 > p.horizon_s:
            self.counts["plans_expired"] += 1        # would never be usable: keep the held plan
        elif self.last_t >= 0 and (p.t_ns - self.last_t) * 1e-9 > p.horizon_s:
            self.counts["plans_future"] += 1         # from an old clock: would block the new plans
        elif self.selector.add(p):
            self._last_key = key

    def _reset(self, st: State) -> None:
        self.counts["clock_resets"] += 1
        self.notes.warning(f"simulated time went back from {self.last_t * 1e-9:.3f} s to "
                           f"{st.t_ns * 1e-9:.3f} s (motor_sim restarted or reset?): plan selector reset")
        self._rejected_before += self.selector.rejected_old
        self.selector = PlanSelector(self.delay_ns)
        self._last_key = None
        self.last_t = st.t_ns
        self._reset_t = st.t_ns
        self._episode_from = (self.core.ticks, self.core.fallback_ticks)
        self.covered_until = -1

    # ------------------------------------------------------------------ outputs
    def missing_plan_t0(self, t_ns: int) -> int | None:
        """lockstep: t0 of the plan the setpoint for ``t_ns`` needs and that is not in hand yet
        (None: ready; always None in realtime)."""
        if not self.lockstep:
            return None
        need = required_plan_t0(t_ns, self.period_ns, self.delay_ns)
        have = self.selector.newest_t0()
        return need if need is not None and (have is None or have < need) else None

    def setpoint(self, st: State) -> Setpoint:
        """The setpoint for the tick of ``st``: the newest usable plan at t - t0, else the fallback."""
        sp = self._at(st, st.t_ns)
        self.seq += 1
        self.fallback = sp.fallback
        self._cover(st.t_ns, st.t_ns, self.io_ns)
        return sp

    def window(self, st: State, ticks: int, step_ns: int) -> Setpoint:
        """The setpoint for the tick of ``st`` (as :meth:`setpoint`) with, in ``ahead``, the
        setpoints of the next ``ticks - 1`` ticks (``step_ns`` apart) computed from the same state
        and the plans in hand: what the ticks will get if no newer plan or state comes first.

        Only the first tick advances the step (plan selection, the hold's ramp and solves, the
        counters); the ticks ahead are computed on a copy and forgotten, so a window changes
        nothing that the next one, from a newer state, computes again. The window stops early
        where the gains would change (the damping fallback begins or ends inside it)."""
        sp = self.setpoint(st)                    # covers the state's tick; the ticks ahead below
        if ticks <= 1:
            return sp
        fast = self._ahead_on_plan(st.t_ns, ticks, step_ns)
        if fast is None:
            fast = self._ahead_in_hold(st.t_ns, ticks, step_ns)
        if fast is not None:
            self._cover(st.t_ns, st.t_ns + (ticks - 1) * step_ns, step_ns)
            return _with_ahead(sp, fast, step_ns)
        saved = self._save()
        rows = []
        try:
            for j in range(1, ticks):
                s = self._at(st, st.t_ns + j * step_ns, ahead=True)
                if not (s.kp is sp.kp or np.array_equal(s.kp, sp.kp)) or not (
                        s.kd is sp.kd or np.array_equal(s.kd, sp.kd)):
                    break
                rows.append((s.q_des, s.qd_des, s.tau_ff))
        finally:
            self._restore(saved)
        self._cover(st.t_ns, st.t_ns + len(rows) * step_ns, step_ns)
        if not rows:
            return sp
        return _with_ahead(sp, np.array(rows), step_ns)

    def _ahead_on_plan(self, t_ns: int, ticks: int, step_ns: int) -> np.ndarray | None:
        """The window's ticks ahead when they all just follow plans (the plan in use, then each plan
        in hand that takes over inside the window, as :meth:`PlanSelector.select` would switch to
        it; no blend, every plan fresh and inside its horizon at the ticks it serves): each plan
        evaluated at its ticks in one pass (``evaluate_many``), else None (computed tick by tick)."""
        core, sel, h = self.core, self.selector, self.core.hold
        plan = sel.current
        if plan is None or core.mode != "plan" or t_ns < plan.t_start_ns:
            return None
        # (StanceHold.fresh keeps state: here only its outcome, unchanged while every plan is fresh)
        if h is not None and (h.r != 0.0 or h.probation):
            return None
        n = ticks - 1
        times = t_ns + step_ns * np.arange(1, ticks)
        out = np.empty((n, 3, NJ))
        pending, i, j = sel._pending, 0, 0
        while j < n:
            while i < len(pending) and sel.takes_over_at(pending[i]) <= times[j]:
                plan, i = pending[i], i + 1
            j_end = n if i == len(pending) else max(j + 1, int(np.searchsorted(times, sel.takes_over_at(pending[i]))))
            last = int(times[j_end - 1])
            if (last - plan.t_start_ns) * 1e-9 > plan.horizon_s:
                return None
            if h is not None and last - plan.t_start_ns > h.after_ns:
                return None
            out[j:j_end] = evaluate_many(plan, (times[j:j_end] - plan.t_start_ns) * 1e-9, self._table_of(plan))
            j = j_end
        return out

    def _ahead_in_hold(self, t_ns: int, ticks: int, step_ns: int) -> np.ndarray | None:
        """The window's ticks ahead in the full stance hold that no plan can end inside the window
        (none in hand takes over in it; the one in use, if any, stale or on probation with too few
        plans in a row to end it): the hold's targets ramped between its last two solves, zero joint rate,
        in one pass (:meth:`StanceHold.hold_target` without a solve, as the tick-by-tick path
        computes them), else None."""
        core, sel, h = self.core, self.selector, self.core.hold
        if h is None or core.mode != "hold" or h.r < 1.0:
            return None
        end = t_ns + (ticks - 1) * step_ns
        if sel._pending and sel.takes_over_at(sel._pending[0]) <= end:
            return None
        cur = sel.current
        if cur is not None and not (t_ns - cur.t_start_ns > h.after_ns
                                    or (h.probation and h.cadence < RESUME_AFTER_PLANS)):
            return None
        out = np.zeros((ticks - 1, 3, NJ))
        target, prev = h.target, h._prev
        if prev is None:
            out[:, 0], out[:, 2] = target.q, target.tau
        else:
            a = np.clip((t_ns + step_ns * np.arange(1, ticks) - h._t_solve) / h.update_ns, 0.0, 1.0)[:, None]
            out[:, 0] = (1 - a) * prev.q + a * target.q
            out[:, 2] = (1 - a) * prev.tau + a * target.tau
        return out

    def _table_of(self, plan: Plan) -> np.ndarray:
        """``plan_table(plan)``, kept for the few newest plans of the fast window path."""
        for p, table in self._tables:
            if p is plan:
                return table
        table = plan_table(plan)
        self._tables = [(plan, table), *self._tables[:3]]
        return table

    def _cover(self, first_ns: int, last_ns: int, step_ns: int) -> None:
        """Count the ticks first..last that no setpoint sent before covered (``ticks_covered``, the
        diag's ``ticks``)."""
        start = max(first_ns, self.covered_until + step_ns) if self.covered_until >= 0 else first_ns
        if last_ns >= start:
            self.ticks_covered += (last_ns - start) // step_ns + 1
            self.covered_until = last_ns

    def _at(self, st: State, t_ns: int, ahead: bool = False) -> Setpoint:
        plan = self.selector.select(t_ns)
        if self.core.hold is not None:   # plans stale or missing: the stance hold, damping once fallen
            return self.core.held(plan, st, self.seq, t_ns=t_ns, ahead=ahead)
        if plan is None:                 # no usable plan: the damping fallback (the one place for it)
            return self.core.fallback(t_ns, self.seq)
        return self.core.sample(plan, t_ns, self.seq)

    def _save(self) -> tuple:
        sel, core, hold = self.selector, self.core, self.core.hold
        return (dict(sel.__dict__), list(sel._pending), dict(core.__dict__),
                None if hold is None else dict(hold.__dict__))

    def _restore(self, saved: tuple) -> None:
        sel, pending, core, hold = saved
        self.selector.__dict__.update(sel)
        self.selector._pending = pending
        self.core.__dict__.update(core)
        if hold is not None:
            self.core.hold.__dict__.update(hold)

    def figures(self) -> dict:
        """The step's counters for the diag."""
        # ticks: plant ticks a setpoint was sent for (1000 per simulated second when every tick is
        # served); steps: the step's own (one per window in realtime, one per tick in lockstep)
        return {"ticks": self.ticks_covered, "steps": self.core.ticks,
                "fallback_ticks": self.core.fallback_ticks,
                "plans_rejected_old": self._rejected_before + self.selector.rejected_old,
                **self.counts, "fallback": bool(self.core.ticks and self.fallback),
                "mode": self.core.mode, "hold_ticks": self.core.hold_ticks,
                "hold_entries": self.core.hold.entries if self.core.hold is not None else 0,
                "hold_steps": self.core.hold.steps if self.core.hold is not None else 0,
                "episode_ticks": self.core.ticks - self._episode_from[0],
                "episode_fallback_ticks": self.core.fallback_ticks - self._episode_from[1]}


def _with_ahead(sp: Setpoint, ahead: np.ndarray, step_ns: int) -> Setpoint:
    """``sp`` with a window ahead (built like a decoded message: the fields are checked already)."""
    out = object.__new__(Setpoint)
    out.__dict__.update(sp.__dict__, ahead=ahead, step_ns=step_ns)
    return out
