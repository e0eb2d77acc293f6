"""Interpolation of the newest usable plan at the current simulated time (pure).

The plan carries t0 (simulated time of the state it was solved from); the setpoint for time t is the
plan evaluated at s = t - t0, which is the paper's delay compensation. q_j and q_dot_j are linear
between knots; tau_j is linear between the knots where the plan has torques (the NMPC keeps torques
only at k = 0, 1) and held after the last. A plan is usable from ``t0 + delay`` (``delay`` = 0 in
realtime: a plan is used as soon as it arrives) until ``t0 + horizon``; with no usable plan the
setpoint is the damping fallback: kp = 0, kd = fallback_kd, zero velocity and torque.
"""
from __future__ import annotations

import numpy as np

from shared.config import InterpolatorConfig
from shared.messages import Plan, Setpoint, State
from shared.ordering import order_key
from shared.robot.layout import NJ
from services.interpolator.hold import blend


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


def evaluate_many(plan: Plan, s: np.ndarray, qv: np.ndarray | None = None) -> np.ndarray:
    """(len(s), 3, 18): :func:`evaluate` at each of the times ``s`` (0 <= s <= horizon), in one
    numpy pass with the same formulas. ``qv``: ``plan_table(plan)`` if the caller keeps it."""
    knots = plan.knots_s
    k = np.searchsorted(knots, s, side="right") - 1
    np.minimum(k, len(knots) - 2, out=k)
    np.maximum(k, 0, out=k)
    a = ((s - knots[k]) / (knots[k + 1] - knots[k]))[:, None]
    if qv is None:
        qv = plan_table(plan)
    out = np.empty((len(s), 3, NJ))
    out[:, :2].reshape(len(s), 2 * NJ)[:] = (1 - a) * qv[k] + a * qv[k + 1]
    nt = plan.tau.shape[0]
    if nt == 1:
        out[:, 2] = plan.tau[0]
    else:
        kt = np.minimum(k, nt - 2)
        at = ((s - knots[kt]) / (knots[kt + 1] - knots[kt]))[:, None]
        out[:, 2] = (1 - at) * plan.tau[kt] + at * plan.tau[kt + 1]
        held = s >= knots[nt - 1]
        if held.any():
            out[held, 2] = plan.tau[nt - 1]
    return out


def plan_table(plan: Plan) -> np.ndarray:
    """(knots, 36): the joint positions and rates of ``plan`` side by side (for evaluate_many)."""
    return np.concatenate((plan.q[:, 6:], plan.v[:, 6:]), axis=1)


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

    def takes_over_at(self, plan: Plan) -> int:
        """When a plan in hand becomes the one in use [ns]: t0 + delay, and not before its start."""
        return max(plan.t_ns + self.delay_ns, plan.t_start_ns)

    def select(self, t_ns: int) -> Plan | None:
        """Newest plan with t0 + delay <= t and t_start <= t (None if there is none, or it is stale)."""
        while self._pending and self.takes_over_at(self._pending[0]) <= t_ns:
            self.current = self._pending.pop(0)
        p = self.current
        if p is None or t_ns < p.t_start_ns or (t_ns - p.t_start_ns) * 1e-9 > p.horizon_s:
            return None
        return p

    def newest_t0(self) -> int | None:
        newest = self._pending[-1] if self._pending else self.current
        return None if newest is None else newest.t_ns


class Interpolator:
    """Setpoints from plans (``sample``) or the damping fallback; ``ticks``, ``fallback_ticks``.

    ``hold`` (``hold.StanceHold``): ``held`` blends the plans with a stance hold when they stop
    coming (``hold_ticks``; ``mode`` of the last setpoint: plan, blend, hold or damping)."""

    def __init__(self, cfg: InterpolatorConfig, kp: float, kd: float, hold=None):
        self.cfg = cfg
        self.hold = hold
        self.mode = "none"
        self.hold_ticks = 0
        self._last_plan: Plan | None = None
        self._kp = np.full(NJ, kp)
        self._kd = np.full(NJ, kd)
        self._fb_kp = np.zeros(NJ)
        self._fb_kd = np.full(NJ, cfg.fallback_kd)
        self._zero = np.zeros(NJ)
        self.fallback_ticks = 0
        self.ticks = 0

    def sample(self, plan: Plan | None, t_ns: int, seq: int = 0) -> Setpoint:
        """The setpoint for the tick at ``t_ns``: ``plan`` evaluated at t - t0, or the fallback."""
        if plan is None:
            return self.fallback(t_ns, seq)
        self.ticks += 1
        self.mode = "plan"
        q, qd, tau = evaluate(plan, (t_ns - plan.t_start_ns) * 1e-9)
        return Setpoint(seq=seq, t_ns=t_ns, plan_seq=plan.seq, fallback=False, q_des=q, qd_des=qd,
                        tau_ff=tau, kp=self._kp, kd=self._kd)

    def fallback(self, t_ns: int, seq: int = 0) -> Setpoint:
        """The damping fallback (no usable plan): kp = 0, kd = fallback_kd, zero rate and torque."""
        self.ticks += 1
        self.fallback_ticks += 1
        self.mode = "damping"
        z = self._zero
        return Setpoint(seq=seq, t_ns=t_ns, plan_seq=-1, fallback=True, q_des=z, qd_des=z, tau_ff=z,
                        kp=self._fb_kp, kd=self._fb_kd)

    def held(self, plan: Plan | None, state: State, seq: int = 0, t_ns: int | None = None,
             ahead: bool = False) -> Setpoint:
        """With a hold: the setpoint for ``state``'s tick from ``plan`` (the newest usable, or None),
        blended with the stance hold while ``plan`` is stale or missing; damping once fallen.
        ``t_ns``: a later tick's setpoint computed from ``state`` (a window's, ``ahead``: the hold
        is not re-solved for it)."""
        h, t_ns = self.hold, state.t_ns if t_ns is None else t_ns
        if state.fell:                      # last resort: the robot is down
            return self.fallback(t_ns, seq)
        if plan is not None:
            self._last_plan = plan
        last = self._last_plan
        stale_since = None if last is None else last.t_start_ns + h.after_ns
        w = h.weight(plan is not None and h.fresh(plan.t_start_ns, t_ns), t_ns, stale_since)
        side = None
        if last is not None and w < 1.0:
            side = evaluate(last, min(max((t_ns - last.t_start_ns) * 1e-9, 0.0), last.horizon_s))
        self.ticks += 1
        if w <= 0.0 and side is not None:
            self.mode = "plan"
            q, qd, tau = side
            return Setpoint(seq=seq, t_ns=t_ns, plan_seq=last.seq, fallback=False, q_des=q, qd_des=qd,
                            tau_ff=tau, kp=self._kp, kd=self._kd)
        self.hold_ticks += 1
        q, qd, tau = blend(w, side, h.hold_target(state, t_ns, solve=not ahead))
        full = side is None or w >= 1.0
        self.mode = "hold" if full else "blend"
        return Setpoint(seq=seq, t_ns=t_ns, plan_seq=-1 if full else last.seq, fallback=full, q_des=q,
                        qd_des=qd, tau_ff=tau, kp=self._kp, kd=self._kd)
