"""Predictive delay compensation: the planner solves from the state predicted at the time its plan
starts to be used (pure numpy; no transport, no clock).

A plan solved from the state measured at t_m is used from t_m + d (d: the computation and
transport delay). With ``planner.delay_compensation: interpolate`` the plan still starts at t_m
from the measured state, and the interpolator evaluates it at t - t_m (the paper's "linearly
interpolating the solved trajectory forward in time"): the first d of every plan are never used
and its first interval, where the torques are, is anchored at a state that is d old when it is
applied. With ``predict`` the measured state is rolled forward over d with the plans that are
being executed during [t_m, t_m + d] (they are known: the planner made them), the plan is solved
from that predicted state with its first knot standing for t_m + d (``Plan.t_start_ns``), and the
interpolator evaluates it at t - t_start.

Rollout ("measured state rolled forward with the plan being executed"): on each piece of
[t_m, t_m + d] the plant follows the plan that the interpolator uses there, the newest plan whose
start is at or before that time; the predicted state is the measured one plus the increments of
q and v of those plans over their pieces, so the measured tracking error is carried over and the
planned motion is added. Joint and base coordinates alike (planner coordinates, Euler ZYX).

Expected delay: fixed (``lockstep.delay_s``) in lockstep; in realtime a robust running estimate
(``DelayEstimate``: an upper quantile of the planner's own recent tick times plus an allowance:
the transport and the interpolator's window period, ``shared.config.plan_wait_s``), rounded to the
1 kHz tick.
"""
from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

import numpy as np

from shared.messages import Plan, State, VelocityCommand
from shared.robot.conventions import mujoco_to_planner


@dataclass(frozen=True)
class Start:
    """The state a plan is solved from and the time its first knot stands for."""

    t_ns: int            #: time of knot 0 [ns]
    q: np.ndarray        #: (24,) planner coordinates
    v: np.ndarray        #: (24,) planner coordinates


def plan_state(plan: Plan, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(q (24,), v (24,)) of ``plan`` at absolute time ``t_ns``: linear between knots, held at the ends."""
    s = (t_ns - plan.t_start_ns) * 1e-9
    knots = plan.knots_s
    k = int(np.clip(np.searchsorted(knots, s, side="right") - 1, 0, len(knots) - 2))
    a = float(np.clip((s - knots[k]) / (knots[k + 1] - knots[k]), 0.0, 1.0))
    return ((1 - a) * plan.q[k] + a * plan.q[k + 1], (1 - a) * plan.v[k] + a * plan.v[k + 1])


class Rollout:
    """The plans being executed, by the time they start to be used; rolls a state forward along them."""

    def __init__(self, keep_s: float = 0.5):
        self.keep_ns = int(keep_s * 1e9)
        self._starts: list[int] = []
        self._plans: list[Plan] = []

    def add(self, plan: Plan) -> None:
        """Record ``plan`` (used from ``plan.t_start_ns`` until a newer plan starts)."""
        i = bisect.bisect_right(self._starts, plan.t_start_ns)
        self._starts.insert(i, plan.t_start_ns)
        self._plans.insert(i, plan)
        cutoff = self._starts[-1] - self.keep_ns
        while len(self._starts) > 1 and self._starts[1] <= cutoff:   # plan 0 no longer in use
            del self._starts[0], self._plans[0]

    def clear(self) -> None:
        self._starts.clear()
        self._plans.clear()

    def __len__(self) -> int:
        return len(self._plans)

    def predict(self, t_from_ns: int, q: np.ndarray, v: np.ndarray, t_to_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(q, v) at ``t_to_ns`` from (q, v) at ``t_from_ns``: plus the increments of the plan used on
        each piece between the two times. Where no plan is in use (before the first), nothing moves."""
        q, v = np.array(q, dtype=float), np.array(v, dtype=float)
        t = t_from_ns
        while t < t_to_ns:
            i = bisect.bisect_right(self._starts, t) - 1        # the plan in use at t
            nxt = self._starts[i + 1] if i + 1 < len(self._starts) else t_to_ns
            end = min(t_to_ns, max(nxt, t + 1))
            if i >= 0:
                p = self._plans[i]
                if (end - p.t_start_ns) * 1e-9 <= p.horizon_s:
                    q0, v0 = plan_state(p, t)
                    q1, v1 = plan_state(p, end)
                    q += q1 - q0
                    v += v1 - v0
            t = end
        return q, v


class DelayEstimate:
    """Realtime: an upper quantile of the planner's recent tick times plus a transport allowance [s]."""

    def __init__(self, initial_s: float, transport_s: float, window: int = 50, quantile: float = 0.8,
                 tick_s: float = 0.001, max_s: float = 0.1):
        self.samples: deque[float] = deque(maxlen=window)
        self.initial_s, self.transport_s, self.q, self.tick_s, self.max_s = (
            initial_s, transport_s, quantile, tick_s, max_s)

    def add(self, tick_s: float) -> None:
        if np.isfinite(tick_s) and tick_s >= 0:
            self.samples.append(float(tick_s))

    @property
    def value_s(self) -> float:
        base = float(np.quantile(self.samples, self.q)) if len(self.samples) >= 5 else self.initial_s
        d = min(base + self.transport_s, self.max_s)
        return round(d / self.tick_s) * self.tick_s


class PredictivePlanner:
    """Wraps the NMPC: ``plan(state, command)`` solves from the state predicted ``delay`` ahead.

    ``delay_s`` is fixed (lockstep); ``estimate`` (realtime) replaces it with the running estimate fed
    by the planner's own tick times (``timing_ms["total"]`` of every plan). ``stats`` goes to the diag.
    """

    mode = "nmpc"

    def __init__(self, planner, delay_s: float, estimate: DelayEstimate | None = None):
        self.planner = planner
        self.delay_s = float(delay_s)
        self.estimate = estimate
        self.rollout = Rollout()
        self._stats = {"delay_ms": self.delay_s * 1e3, "predicted_ms": 0.0}

    @property
    def stats(self) -> dict:
        """The NMPC's counters (resets, line-search rejections, relaxed collision rows) and the
        delay figures of the last plan (for the diag)."""
        return {**getattr(self.planner, "stats", {}), **self._stats}

    def reset(self) -> None:
        """Start over as a new one would (a new episode): the NMPC reset, no plans to roll along,
        the delay estimate back to its initial value."""
        self.planner.reset()
        self.rollout.clear()
        if self.estimate is not None:
            self.estimate.samples.clear()
        self._stats = {"delay_ms": self.delay_s * 1e3, "predicted_ms": 0.0}

    def __getattr__(self, name):            # size, n, backend, compile_s, ... of the NMPC
        return getattr(self.planner, name)

    def expected_delay_ns(self) -> int:
        d = self.estimate.value_s if self.estimate is not None else self.delay_s
        return int(round(d * 1e6)) * 1000

    def plan(self, state: State, cmd: VelocityCommand) -> Plan:
        d_ns = self.expected_delay_ns()
        t_start = state.t_ns + d_ns
        q, v = mujoco_to_planner(state.q, state.v)
        qp, vp = self.rollout.predict(state.t_ns, q, v, t_start)
        plan = self.planner.plan(state, cmd, start=Start(t_start, qp, vp))
        self.rollout.add(plan)
        if self.estimate is not None:
            self.estimate.add(plan.timing_ms.get("total", 0.0) * 1e-3)
        self._stats = {"delay_ms": d_ns * 1e-6, "predicted_ms": (t_start - state.t_ns) * 1e-6}
        return plan
