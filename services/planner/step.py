"""The planner step: all of the planner's policy on decoded messages (pure).

One plan per tick from the newest usable state (realtime), or from every state whose t is a
multiple of the planner period (lockstep, where the interpolator and motor_sim wait for it).
Velocity commands go into the :class:`~services.planner.core.CommandBook` when the next plan is
made (one on receipt, ``t_apply_ns = 0``, applies from that plan's state).

A state at or before the newest one is skipped (``states_old``; ``states_skipped`` are usable
ones passed over for a newer one of the same batch); a stream of states running below the newest
time is a restarted motor_sim (sim time went back): the planner starts over (``reset()``: no warm start or gait
from the old clock; rebuilt if it has no reset) and the velocity command in force carries over from t = 0 (``clock_resets``).
A restarted planner needs no resync: every plan is solved from the current state.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Iterable, Sequence

from shared.config import PlannerConfig, StackConfig, lockstep_period_ns, plan_wait_s
from shared.messages import Plan, State, VelocityCommand
from shared.notes import Notes
from shared.ordering import ClockWatch
from services.planner.core import CommandBook, make_planner


class PlannerStep:
    """States and velocity commands in, the plan to publish (with its seq) out; counters for the diag."""

    def __init__(self, cfg: StackConfig, make: Callable[[PlannerConfig], object] | None = None):
        self.cfg = cfg
        self.lockstep = cfg.mode == "lockstep"
        if make is None:     # the expected delay: lockstep's modelled one, or estimated (realtime)
            delay_s = cfg.lockstep.delay_s if self.lockstep else None
            gains = (cfg.motor_sim.kp, cfg.motor_sim.kd)
            make = lambda pc: make_planner(pc, delay_s, wait_s=plan_wait_s(cfg), motor_gains=gains)   # noqa: E731
        self.period_ns = lockstep_period_ns(cfg) if self.lockstep else int(round(1e9 / cfg.planner.rate_hz))
        self._make = make
        self.planner = make(cfg.planner)       #: has plan(state, command) -> Plan
        self._planner_notes = self._notes_of(self.planner)
        self.book = CommandBook.standing(cfg.commands.default_height)
        self.clock = ClockWatch()
        self.counts = {"plans": 0, "states_skipped": 0, "states_old": 0, "clock_resets": 0}
        self.notes = Notes()
        self.last_t = 0                        #: newest usable state time [ns]
        self.last_total_ms = 0.0               #: the last plan's total solve time [ms]
        self.seq = 0                           #: seq of the next plan
        self._cmds: list[VelocityCommand] = []  # received, not yet in the book
        self.episode_plans = 0                 #: plans since the clock last went back (wbmpc reset)

    def add_commands(self, cmds: Iterable[VelocityCommand]) -> None:
        self._cmds.extend(cmds)

    def tick(self, states: Sequence[State], cmds: Iterable[VelocityCommand] = ()) -> Plan | None:
        """What arrived since the last tick (arrival order) -> the plan to publish, or None."""
        self._cmds.extend(cmds)
        st, n_old, n_skipped = self.clock.newest_usable(states, self._reset)
        self.counts["states_old"] += n_old
        self.counts["states_skipped"] += n_skipped
        if st is None:
            return None
        self.last_t = st.t_ns
        if self.lockstep and st.t_ns % self.period_ns:
            return None
        return self.plan(st)

    def plan(self, st: State) -> Plan:
        """The plan solved from ``st`` (the one place a state is handed to the planner)."""
        self._book_commands(st.t_ns)
        plan = self.planner.plan(st, self.book.at(st.t_ns))
        if self._planner_notes is not None:
            self.notes.extend(self._planner_notes.drain())
        plan = dataclasses.replace(plan, seq=self.seq)
        self.seq += 1
        self.counts["plans"] += 1
        self.episode_plans += 1
        self.last_total_ms = plan.timing_ms.get("total", 0.0)
        return plan

    @staticmethod
    def _notes_of(planner) -> Notes | None:
        """The planner's own notes (the coarse NMPC's switches), if it keeps any."""
        notes = getattr(planner, "notes", None)
        return notes if isinstance(notes, Notes) else None

    def _book_commands(self, now_ns: int) -> None:
        for c in self._cmds:
            self.book.add(c, now_ns)
        self._cmds.clear()

    def _reset(self, st: State) -> None:
        self.counts["clock_resets"] += 1
        self.notes.warning(f"simulated time went back from {self.last_t * 1e-9:.3f} s to "
                           f"{st.t_ns * 1e-9:.3f} s (motor_sim restarted or reset?): planner started over")
        self._book_commands(self.last_t)
        current = self.book.at(self.last_t)
        self.book = CommandBook(dataclasses.replace(current, t_apply_ns=0))
        reset = getattr(self.planner, "reset", None)
        if reset is not None:
            reset()          # as new, in place: a rebuild cost ~26-46 MB of heap per reset (never returned)
        else:
            self.planner = self._make(self.cfg.planner)
            self._planner_notes = self._notes_of(self.planner)
        self.episode_plans = 0

    def figures(self) -> dict:
        """The step's counters, the planner's own figures and the command in force (``cmd_*``)."""
        c = self.book.at(self.last_t)
        return {**self.counts, "total_ms": self.last_total_ms, "mode": self.cfg.planner.mode,
                "episode_plans": self.episode_plans, "cmd_vx": c.vx, "cmd_vy": c.vy, "cmd_wz": c.wz,
                "cmd_height": c.height, **getattr(self.planner, "stats", {})}
