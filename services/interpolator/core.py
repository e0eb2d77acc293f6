"""Interpolation of the newest usable plan at the current simulated time (pure).

The plan carries t0 (simulated time of the state it was solved from); the setpoint for time t is the
plan evaluated at s = t - t0, which is the paper's delay compensation. q_j and q_dot_j are linear
between knots; tau_j is linear between the knots where the plan has torques (the NMPC keeps torques
only at k = 0, 1) and held after the last. A plan is usable from ``t0 + delay`` (``delay`` = 0 in
realtime: a plan is used as soon as it arrives) until ``t0 + horizon``; with no usable plan the
setpoint is the damping fallback: kp = 0, kd = fallback_kd, zero velocity and torque.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.config import InterpolatorConfig
from shared.faults import order_key
from shared.messages import Plan
from shared.robot.layout import NJ


@dataclass(frozen=True)
class Sample:
    """A setpoint computed for one tick."""

    t_ns: int
    plan_seq: int          #: -1 in fallback
    fallback: bool
    q_des: np.ndarray      #: (18,) [rad]
    qd_des: np.ndarray     #: (18,) [rad/s]
    tau_ff: np.ndarray     #: (18,) [N m]
    kp: np.ndarray         #: (18,)
    kd: np.ndarray         #: (18,)
    mode: str = "plan"     #: plan | blend (plan and stance hold) | hold | damping


def evaluate(plan: Plan, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint (q, q_dot, tau) of ``plan`` at ``s`` seconds after t0; 0 <= s <= horizon."""
    knots = plan.knots_s
    k = int(np.searchsorted(knots, s, side="right") - 1)
    k = min(max(k, 0), len(knots) - 2)
    a = (s - knots[k]) / (knots[k + 1] - knots[k])
    q = (1 - a) * plan.q[k, 6:] + a * plan.q[k + 1, 6:]
    qd = (1 - a) * plan.v[k, 6:] + a * plan.v[k + 1, 6:]
    nt = plan.tau.shape[0]
    if nt == 1 or s >= knots[nt - 1]:
        tau = plan.tau[nt - 1].copy()
    else:
        kt = min(k, nt - 2)
        at = (s - knots[kt]) / (knots[kt + 1] - knots[kt])
        tau = (1 - at) * plan.tau[kt] + at * plan.tau[kt + 1]
    return q, qd, tau


class PlanSelector:
    """Keeps the newest usable plan; rejects plans older than one already held (by t0, then seq)."""

    def __init__(self, delay_ns: int = 0):
        self.delay_ns = delay_ns
        self._pending: list[Plan] = []
        self.current: Plan | None = None
        self.rejected_old = 0

    def add(self, plan: Plan) -> bool:
        newest = self._pending[-1] if self._pending else self.current
        if newest is not None and order_key(plan) <= order_key(newest):
            self.rejected_old += 1
            return False
        self._pending.append(plan)
        return True

    def select(self, t_ns: int) -> Plan | None:
        """Newest plan with t0 + delay <= t and t_start <= t (None if there is none, or it is stale)."""
        while self._pending and max(self._pending[0].t_ns + self.delay_ns, self._pending[0].t_start_ns) <= t_ns:
            self.current = self._pending.pop(0)
        p = self.current
        if p is None or t_ns < p.t_start_ns or (t_ns - p.t_start_ns) * 1e-9 > p.horizon_s:
            return None
        return p

    def newest_t0(self) -> int | None:
        newest = self._pending[-1] if self._pending else self.current
        return None if newest is None else newest.t_ns


class Interpolator:
    """Setpoints from the plan in use; ``hold`` (``hold.StanceHold``): when plans stop, blend into a
    stance hold rather than damp (``sample`` needs the state then)."""

    def __init__(self, cfg: InterpolatorConfig, kp: float, kd: float, hold=None):
        self.cfg = cfg
        self.hold = hold
        self._last_plan: Plan | None = None
        self.hold_ticks = 0
        self._kp = np.full(NJ, kp)
        self._kd = np.full(NJ, kd)
        self._fb_kp = np.zeros(NJ)
        self._fb_kd = np.full(NJ, cfg.fallback_kd)
        self._zero = np.zeros(NJ)
        self.fallback_ticks = 0
        self.ticks = 0

    def sample(self, plan: Plan | None, t_ns: int, state=None) -> Sample:
        """The setpoint for ``t_ns`` from ``plan`` (None: no usable plan); with a hold, ``state``
        (the ``State`` at ``t_ns``) is required."""
        self.ticks += 1
        if self.hold is not None:
            return self._sample_with_hold(plan, t_ns, state)
        if plan is None:
            self.fallback_ticks += 1
            return Sample(t_ns, -1, True, self._zero, self._zero, self._zero, self._fb_kp, self._fb_kd)
        q, qd, tau = evaluate(plan, (t_ns - plan.t_start_ns) * 1e-9)
        return Sample(t_ns, plan.seq, False, q, qd, tau, self._kp, self._kd)

    def _damping(self, t_ns: int) -> Sample:
        self.fallback_ticks += 1
        return Sample(t_ns, -1, True, self._zero, self._zero, self._zero, self._fb_kp, self._fb_kd, "damping")

    def _sample_with_hold(self, plan: Plan | None, t_ns: int, state) -> Sample:
        from services.interpolator.hold import blend
        h = self.hold
        if state is None:
            raise ValueError("Interpolator with a hold: sample() needs the state")
        if state.fell:                      # last resort: the robot is down
            return self._damping(t_ns)
        if plan is not None:
            self._last_plan = plan
        last = self._last_plan
        w = h.weight(plan is not None and h.fresh(plan.t_start_ns, t_ns), t_ns)
        side = None
        if last is not None and w < 1.0:
            s = min(max((t_ns - last.t_start_ns) * 1e-9, 0.0), last.horizon_s)
            side = evaluate(last, s)
        if w <= 0.0 and side is not None:
            return Sample(t_ns, last.seq, False, *side, self._kp, self._kd, "plan")
        self.hold_ticks += 1
        q, qd, tau = blend(w, side, h.hold_target(state))
        if side is None or w >= 1.0:
            return Sample(t_ns, -1, True, q, qd, tau, self._kp, self._kd, "hold")
        return Sample(t_ns, last.seq, False, q, qd, tau, self._kp, self._kd, "blend")
