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
start is at or before that time. The predicted state is the plan's state at the piece's end plus
the plant's error to the plan (planner coordinates, Euler ZYX):
- the base's error (unactuated) is carried over unchanged: the measured state plus the plan's
  increments of q and v;
- a joint's error is carried over unchanged as the base's (``planner.delay_joint_error: carry``,
  the default), or decays as the motor PD makes it decay (``decay``, :class:`JointTracking`).
Why a joint's error may decay: the interpolator sends the plan's joint positions and velocities to
the motor PD as setpoints (its torques as feedforward), so the plant does not keep an error to the
plan: an arm's joint (inertia 0.015-0.09 kg m^2, kp 50, kd 2) loses a velocity error within 10-20 ms
and turns a position error into a velocity towards the plan. Carried unchanged over a 20 ms delay,
an error is overestimated, the next plan starts from the overestimate and
brings it back within its first interval, and that plan's increments, added to the next measured
state, overestimate the error of the other sign: an oscillation at half the plan rate, the arms'
joints first. In process (lockstep) at 50 plans/s and 20 ms of delay it grows until the robot falls,
standing too; with the error decaying it does not. It is not the default: in realtime it did worse
(falls in the first 1.5 s of a walk with a busy process beside the stack, where carrying did not),
and at 100 plans/s the start state predicted by carrying is the closer one to the plant's (an error
the plant keeps, e.g. from the models' mismatch, does not go away as the decay assumes). Figures:
README, "The joints' error over the delay".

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

from shared.errors import ModelError
from shared.messages import Plan, State, VelocityCommand
from shared.robot.conventions import mujoco_to_pinocchio, mujoco_to_planner
from shared.robot.layout import NJ, NV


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


def pd_transition(inertia: np.ndarray, kp: float, kd: float, h: float) -> np.ndarray:
    """(n, 2, 2): exp(A_j h) for A_j = [[0, 1], [-kp / I_j, -kd / I_j]]: the error (e, e') of a joint
    of inertia I_j under the PD after h seconds (closed form, any damping)."""
    inertia = np.asarray(inertia, dtype=float)
    a, b = kp / inertia, kd / inertia
    s = -0.5 * b                                          # exp(A h) = e^(s h) (cosh(w h) 1 + sinh(w h) / w (A - s 1))
    w = np.sqrt((0.25 * b * b - a).astype(complex))      # imaginary when under-damped
    small = np.abs(w) * h < 1e-6
    w_safe = np.where(small, 1.0, w)
    c = np.cosh(w * h)
    sw = np.where(small, h, np.sinh(w_safe * h) / w_safe)   # sinh(w h) / w -> h
    E = np.empty((len(inertia), 2, 2))
    scale = np.exp(s * h)
    E[:, 0, 0] = (scale * (c - s * sw)).real
    E[:, 0, 1] = (scale * sw).real
    E[:, 1, 0] = (scale * -a * sw).real
    E[:, 1, 1] = (scale * (c + (-b - s) * sw)).real
    return E


class JointTracking:
    """How the plant's joints follow the plan in use: each joint's error to the plan, e = x - plan,
    obeys I_j e'' + kd e' + kp e = 0 (the motor PD with the plan's setpoints; the plan's torques
    carry its own motion), each joint on its own with I_j its diagonal entry of the mass matrix at
    the nominal stance (armature included). Stance legs are tied to the base through the contacts,
    which this leaves out: the base's error is carried unchanged beside the decaying joint errors."""

    def __init__(self, inertia: np.ndarray, kp: float, kd: float):
        self.inertia = np.asarray(inertia, dtype=float)
        if self.inertia.shape != (NJ,) or not np.all(self.inertia > 0):
            raise ModelError(f"JointTracking: {NJ} positive joint inertias needed, got {self.inertia}")
        self.kp, self.kd = float(kp), float(kd)
        self._cache: dict[int, np.ndarray] = {}

    @classmethod
    def at_stance(cls, stance, kp: float, kd: float) -> "JointTracking":
        """The joints' inertias of the planner's model (Pinocchio) at the nominal ``stance``."""
        import pinocchio as pin
        from shared.robot.model import pinocchio_model
        from shared.robot.stance import nominal_qpos
        model = pinocchio_model()
        q, _ = mujoco_to_pinocchio(nominal_qpos(stance), np.zeros(NV))
        M = pin.crba(model, model.createData(), q)          # armature on its diagonal
        return cls(np.diag(M)[6:].copy(), kp, kd)

    def transition(self, h_ns: int) -> np.ndarray:
        """(NJ, 2, 2): the joints' error transition over ``h_ns`` (cached: the pieces are whole ms)."""
        E = self._cache.get(h_ns)
        if E is None:
            if len(self._cache) > 256:
                self._cache.clear()
            E = self._cache[h_ns] = pd_transition(self.inertia, self.kp, self.kd, h_ns * 1e-9)
        return E


class Rollout:
    """The plans being executed, by the time they start to be used; rolls a state forward along them
    (with ``tracking``, the joints' errors to the plan decaying as it says; without, carried)."""

    def __init__(self, keep_s: float = 0.5, tracking: JointTracking | None = None):
        self.keep_ns = int(keep_s * 1e9)
        self.tracking = tracking
        self._starts: list[int] = []
        self._plans: list[Plan] = []

    def add(self, plan: Plan, used_from_ns: int | None = None) -> None:
        """Record ``plan``, used from ``plan.t_start_ns`` (or from ``used_from_ns`` if that is later:
        a plan that came after its start) until a newer plan is."""
        start = plan.t_start_ns if used_from_ns is None else max(plan.t_start_ns, int(used_from_ns))
        i = bisect.bisect_right(self._starts, start)
        self._starts.insert(i, start)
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
        """(q, v) at ``t_to_ns`` from (q, v) at ``t_from_ns``: on each piece between the two times the
        plan in use's increments added (the error to it carried), the joints' error to it decayed
        with ``tracking``. Where no plan is in use (before the first), nothing moves."""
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
                    if self.tracking is not None:
                        E = self.tracking.transition(end - t)
                        eq, ev = q[6:] - q0[6:], v[6:] - v0[6:]
                        q[6:] = q1[6:] + E[:, 0, 0] * eq + E[:, 0, 1] * ev
                        v[6:] = v1[6:] + E[:, 1, 0] * eq + E[:, 1, 1] * ev
                        q[:6] += q1[:6] - q0[:6]
                        v[:6] += v1[:6] - v0[:6]
                    else:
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

    def delay_s(self, tick_s: float) -> float:
        """The delay of a plan whose tick took ``tick_s``: plus the allowance, at most ``max_s``, on the
        1 kHz grid [s]."""
        d = min(tick_s + self.transport_s, self.max_s)
        return round(d / self.tick_s) * self.tick_s

    @property
    def value_s(self) -> float:
        """The expected delay: :meth:`delay_s` of the quantile of the recent ticks."""
        return self.delay_s(float(np.quantile(self.samples, self.q)) if len(self.samples) >= 5 else self.initial_s)


class PredictivePlanner:
    """Wraps the NMPC: ``plan(state, command)`` solves from the state predicted ``delay`` ahead.

    ``delay_s`` is fixed (lockstep); ``estimate`` (realtime) replaces it with the running estimate fed
    by the planner's own tick times (``timing_ms["total"]`` of every plan); ``tracking``: the joints'
    error model of the rollout (None: carried). ``stats`` goes to the diag.
    """

    mode = "nmpc"

    def __init__(self, planner, delay_s: float, estimate: DelayEstimate | None = None,
                 tracking: JointTracking | None = None):
        self.planner = planner
        self.delay_s = float(delay_s)
        self.estimate = estimate
        self.rollout = Rollout(tracking=tracking)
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
        first = len(self.rollout) == 0
        plan = self.planner.plan(state, cmd, start=Start(t_start, qp, vp))
        used_from = None
        if self.estimate is not None and not first:
            # realtime: a tick longer than the expected delay makes the plan late; until it is taken
            # (at most the allowance after the tick) the one before stays in use. Not the first plan:
            # motor_sim holds its clock at t = 0 until it came, and its tick (the NMPC's
            # init_iterations SQP iterations: ~10x a tick) says nothing of the next ones' delay
            # (counted, it raised the 0.8 quantile of the first plans of a realtime run: 52 ms
            # expected at the sixth plan, where the ticks gave ~35)
            tick_s = plan.timing_ms.get("total", 0.0) * 1e-3
            used_from = state.t_ns + int(round(self.estimate.delay_s(tick_s) * 1e9))
            self.estimate.add(tick_s)
        self.rollout.add(plan, used_from)
        self._stats = {"delay_ms": d_ns * 1e-6, "predicted_ms": (t_start - state.t_ns) * 1e-6}
        return plan
