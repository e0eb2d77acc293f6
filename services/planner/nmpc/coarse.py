"""Two knot spacings for one planner: the fine NMPC while its ticks fit the planner period, a coarse
one (same horizon, half the knots: about half the tick) while they do not (realtime, pure).

On this 2-core machine the host at times takes a third of the CPUs (steal): the fine NMPC's tick
then doubles, the plan rate falls to ~50 per second, and at that rate the robot falls where the
dt 50 ms NMPC, planning twice as often, walks (README "A slow machine"). :class:`CoarseSwitch`
decides from the ticks' own durations which NMPC plans next; :class:`SwitchingNmpc` runs the one
decided, the other taking over from the last plan when it changes (``Nmpc.take_over``: the
solution as the warm start, the gait, the command ramp; the QP's duals start from zero, and the
first tick makes two SQP iterations).
"""
from __future__ import annotations

from collections import deque

import numpy as np

from shared.config import CoarseConfig
from shared.errors import WbmpcError
from shared.messages import Plan, State, VelocityCommand
from shared.notes import Notes


class CoarseSwitch:
    """Fine or coarse for the next plan, from the recent ticks [s] and the plant time they were at.

    To coarse when the median of the last ``window`` fine ticks is above ``slow_tick`` of the
    planner period; back to fine when the median of the last ``window`` coarse ticks, times
    ``cost_ratio`` (what a fine tick costs per coarse one), is below ``fast_tick`` of it and coarse
    has run for the dwell. A fine spell shorter than the dwell doubles it (up to ``dwell_max_s``), one
    that lasts resets it: a host whose speed hovers at the threshold does not make it switch at every
    dwell. A switch starts the next window afresh (the other level's ticks say nothing of this one)."""

    def __init__(self, cfg: CoarseConfig, period_s: float):
        if not period_s > 0:
            raise WbmpcError(f"CoarseSwitch: the planner period must be > 0 s, got {period_s!r}")
        self.cfg = cfg
        self.period_s = float(period_s)
        self.coarse = False                  #: the level the next plan is made at
        self.switches = 0                    #: level changes so far
        self.dwell_s = cfg.dwell_s           #: the current minimum coarse spell [s]
        self._ticks: deque[float] = deque(maxlen=cfg.window)
        self._since_ns: int | None = None    # plant time of the last switch
        self.last_median_s = float("nan")    #: the tick median that made the last switch [s]

    def reset(self) -> None:
        self.__init__(self.cfg, self.period_s)

    def observe(self, tick_s: float, coarse: bool, t_ns: int) -> bool:
        """A tick of ``tick_s`` at level ``coarse`` (True: the coarse NMPC) from the state at plant
        time ``t_ns``; returns the level for the next plan."""
        if coarse != self.coarse or not np.isfinite(tick_s) or tick_s < 0:
            return self.coarse               # a tick of the other level (before a switch took hold)
        self._ticks.append(float(tick_s))
        if len(self._ticks) < self.cfg.window:
            return self.coarse
        m = float(np.median(self._ticks))
        since_s = None if self._since_ns is None else (t_ns - self._since_ns) * 1e-9
        if not self.coarse and m > self.cfg.slow_tick * self.period_s:
            if since_s is not None and since_s < self.dwell_s:    # fine did not last: wait longer
                self.dwell_s = min(2.0 * self.dwell_s, self.cfg.dwell_max_s)
            elif since_s is not None:
                self.dwell_s = self.cfg.dwell_s
            self._switch(True, t_ns, m)
        elif (self.coarse and since_s is not None and since_s >= self.dwell_s
              and m * self.cfg.cost_ratio < self.cfg.fast_tick * self.period_s):
            self._switch(False, t_ns, m)
        return self.coarse

    def _switch(self, coarse: bool, t_ns: int, median_s: float) -> None:
        self.last_median_s = median_s
        self.coarse = coarse
        self.switches += 1
        self._since_ns = int(t_ns)
        self._ticks.clear()


class SwitchingNmpc:
    """Two NMPCs (``fine``, ``coarse``: ``Nmpc`` for one robot and horizon at two knot spacings)
    behind one ``plan(state, command, start=None)``; ``switch`` (a :class:`CoarseSwitch`, or anything
    with its ``observe`` and ``reset``) picks which one plans; the one taking over makes
    ``take_over_iterations`` SQP iterations at its first tick. Attributes it does not have (``n``,
    ``size``, ``backend``, ...) are the fine NMPC's."""

    mode = "nmpc"

    def __init__(self, fine, coarse, switch, take_over_iterations: int = 2):
        if coarse.n >= fine.n:
            raise WbmpcError(f"SwitchingNmpc: the coarse NMPC has {coarse.n} knots, the fine one {fine.n}")
        self.fine, self.coarse, self.switch = fine, coarse, switch
        self.take_over_iterations = int(take_over_iterations)
        self.active = fine
        self.coarse_plans = 0
        self.notes = Notes()                 #: a line per switch, for the shell to log

    def __getattr__(self, name):
        return getattr(self.__dict__["fine"], name)

    @property
    def stats(self) -> dict:
        """Both NMPCs' counters summed; the level of the last plan (``coarse``: 1 or 0), the plans
        made coarse and the switches."""
        out = {k: self.fine.stats.get(k, 0) + self.coarse.stats.get(k, 0) for k in self.fine.stats}
        out.update(coarse=int(self.active is self.coarse), coarse_plans=self.coarse_plans,
                   coarse_switches=self.switch.switches, coarse_dwell_s=float(getattr(self.switch, "dwell_s", 0.0)))
        return out

    def reset(self) -> "SwitchingNmpc":
        """As new (a new episode): both NMPCs reset, the fine one planning."""
        self.fine.reset()
        self.coarse.reset()
        self.switch.reset()
        self.active = self.fine
        self.coarse_plans = 0
        return self

    def plan(self, state: State, cmd: VelocityCommand, start=None) -> Plan:
        want = self.coarse if self.switch.coarse else self.fine
        if want is not self.active:
            want.take_over(self.active, self.take_over_iterations)
            self.active = want
        plan = self.active.plan(state, cmd, start)
        is_coarse = self.active is self.coarse
        self.coarse_plans += is_coarse
        t_ns = state.t_ns if start is None else int(start.t_ns)
        if self.switch.observe(plan.timing_ms.get("total", float("nan")) * 1e-3, is_coarse, t_ns) != is_coarse:
            m = getattr(self.switch, "last_median_s", float("nan")) * 1e3
            if is_coarse:
                self.notes.info(f"t = {t_ns * 1e-9:.3f} s: back to the fine NMPC (N {self.fine.n}): coarse tick "
                                f"median {m:.1f} ms")
            else:
                self.notes.info(f"t = {t_ns * 1e-9:.3f} s: to the coarse NMPC (N {self.coarse.n}, dt "
                                f"{self.coarse.dt * 1e3:.0f} ms) for slow ticks: tick median {m:.1f} ms")
        return plan
