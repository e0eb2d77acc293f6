"""Contact schedule, swing height references and knot times of the NMPC (pure numpy).

A periodic heel-to-toe walking gait per contact point. Phase of the left foot
phi_L(t) = frac((t - t_start) / period), right foot phi_R = frac(phi_L + 0.5). In the phase of its
foot, a heel is in stance on [0, duty - heel_lead) (it lifts before the toe: toe-off) and a toe on
[toe_lag, duty) (it lands after the heel: heel strike); the rest of the cycle it swings, with the
height reference h(s) = swing_height (1 - cos 2 pi s) / 2 over its own swing (s in [0, 1]), which
starts and ends at zero height and zero vertical velocity.

Standing: every contact in stance, all heights zero. Walking starts when a non-zero command
arrives, at left phase ``toe_lag`` (left foot fully down, right heel lifting), and stops at the next
such moment of either foot (phase ``toe_lag`` or ``0.5 + toe_lag``) once the command has returned to
zero and the base has slowed down (``settled``): until then the robot steps in place, so that the
steps that brake the walk are planned by the NMPC instead of the stance having to absorb it (a
lateral walk stopped at the next foot strike left the trailing foot to brake the body alone: it
crossed the other foot's plane, and the robot stood with crossed feet or fell). Standing, a
capture point near the edge of the feet (a push: ``push_step``, ``push_step_margin``) starts the
same stepping in place, with a zero command: the NMPC places the steps that stop the base, and the
walk ends once it has settled.

Knot times (the paper's adaptive segmentation): a uniform grid of ``n`` intervals over the
horizon, then the interior knot nearest to each contact switch inside the horizon is moved onto
the switch, so that contact changes happen exactly at knots, as long as every interval keeps at
least ``min_dt_fraction`` of the nominal dt; N (and so the QP's sparsity) never changes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.config import GaitConfig
from shared.errors import ConfigError, WbmpcError
from shared.robot.layout import CONTACTS, NC


_FOOT_OFFSET = {"left": 0.0, "right": 0.5}


def _windows(cfg: GaitConfig) -> list[tuple[float, float, float]]:
    """Per contact: (foot phase offset, stance start, stance end) in phase units."""
    out = []
    for name in CONTACTS:
        side, point = name.split("_")
        if point == "heel":
            out.append((_FOOT_OFFSET[side], 0.0, cfg.duty - cfg.heel_lead))
        else:
            out.append((_FOOT_OFFSET[side], cfg.toe_lag, cfg.duty))
    return out


class Gait:
    """Walking state machine plus the schedule it implies for future times."""

    def __init__(self, cfg: GaitConfig):
        if not 0.5 < cfg.duty < 1.0:
            raise ConfigError(f"planner.nmpc.gait.duty = {cfg.duty}: out of range; valid range (0.5, 1)")
        self.cfg = cfg
        self.win = _windows(cfg)
        self._off, self._a, self._b = (np.array([w[i] for w in self.win]) for i in range(3))
        self.t_start: float | None = None     #: walking since (None: standing)
        self.t_stop: float | None = None      #: walking ends at (None: not stopping)
        self.T = cfg.period_s                 #: current gait period [s] (adapts to the command)
        self._v_f = np.zeros(2)               #: low-passed base planar velocity (world) [m/s] (``settled``)
        self._wz_f = 0.0                      #: low-passed base yaw rate [rad/s]
        self._t_f: float | None = None

    def settled(self, t: float, vx: float, vy: float, wz: float) -> bool:
        """Feed the base's planar velocity (world) [m/s] and yaw rate [rad/s] at time ``t`` [s]
        through a first-order low-pass (time constant ``settle_time_s``); whether the filtered
        planar speed and yaw rate are below ``settle_speed`` and ``settle_yaw_rate``. Signed
        components are filtered, so the sway of stepping in place (the base rocking side to side
        and yawing back and forth) averages out, a drift in one direction does not."""
        c = self.cfg
        a = 1.0 if self._t_f is None else 1.0 - math.exp(-max(0.0, t - self._t_f) / c.settle_time_s)
        self._t_f = t
        self._v_f += a * (np.array((vx, vy)) - self._v_f)
        self._wz_f += a * (wz - self._wz_f)
        return float(np.hypot(*self._v_f)) <= c.settle_speed and abs(self._wz_f) <= c.settle_yaw_rate

    def period_for(self, speed: float) -> float:
        """Gait period [s] for a commanded planar speed [m/s]: ``period_s`` up to ``adapt_speed_lo``,
        then linearly down to ``period_min_s`` at ``adapt_speed_hi`` and above. A shorter period at
        speed keeps the steps (v T / 2 per step) within the legs' reach: at 1.2 m/s and T = 0.6 s a
        step is 0.36 m and the walk fell; at T = 0.4 s it is 0.24 m and it walked (10 ms delay)."""
        c = self.cfg
        if c.adapt_speed_hi <= c.adapt_speed_lo or speed <= c.adapt_speed_lo:
            return c.period_s if speed <= c.adapt_speed_hi else c.period_min_s
        a = min(1.0, (speed - c.adapt_speed_lo) / (c.adapt_speed_hi - c.adapt_speed_lo))
        return c.period_s + a * (c.period_min_s - c.period_s)

    # ------------------------------------------------------------------ state machine
    def update(self, t: float, command_active: bool, speed: float = 0.0,
               base: tuple[float, float, float] | None = None, capture_margin: float | None = None,
               lead: str = "right") -> None:
        """Advance the walking state to time ``t`` [s] given whether the command asks to move and
        its planar speed [m/s] (the period adapts while the command is active; the phase at ``t``
        is kept across a period change). ``base``: the base's (v_x, v_y, w_z) at ``t`` [m/s, rad/s];
        with it a walk whose command has ended goes on, stepping in place, until ``settled``.
        ``capture_margin``: standing, the capture point's distance to the edge of the feet [m]
        (``capture.CapturePoint``); nearer than ``push_step_margin`` (pushed), with ``push_step``,
        the robot starts stepping in place, which ends the same way. ``lead``: the foot that swings
        first when a walk starts ("right": the convention of commanded walks; "left")."""
        if lead not in ("left", "right"):
            raise WbmpcError(f"Gait.update: lead must be 'left' or 'right', got {lead!r}")
        if base is not None:
            settled = self.settled(t, *base)
            command_active = command_active or (self.walking and not settled)
        if (not self.walking and self.cfg.push_step and capture_margin is not None
                and capture_margin < self.cfg.push_step_margin):
            command_active = True
        if self.t_start is not None and self.t_stop is not None and t >= self.t_stop:
            self.t_start = self.t_stop = None
        if command_active:
            T_new = self.period_for(speed)
            if self.t_start is not None and T_new != self.T:
                self.t_start = t - (t - self.t_start) / self.T * T_new
            self.T = T_new
        T = self.T
        if command_active:
            if self.t_start is None:
                # start at left phase toe_lag: the left foot fully down, the right heel lifting;
                # leading with the left foot, half a cycle later (the right foot down)
                self.t_start = t - (self.cfg.toe_lag + (0.5 if lead == "left" else 0.0)) * T
            self.t_stop = None
        elif self.t_start is not None and self.t_stop is None:
            # stop when a landing foot is fully down (left phase toe_lag or 0.5 + toe_lag)
            k = math.floor(((t - self.t_start) / T - self.cfg.toe_lag) / 0.5) + 1
            self.t_stop = self.t_start + (self.cfg.toe_lag + 0.5 * k) * T

    @property
    def walking(self) -> bool:
        return self.t_start is not None

    def _walking_at(self, t: float) -> bool:
        return (self.t_start is not None and t >= self.t_start
                and (self.t_stop is None or t < self.t_stop))

    # ------------------------------------------------------------------ schedule
    def _walking_mask(self, ts: np.ndarray) -> np.ndarray:
        if self.t_start is None:
            return np.zeros(len(ts), dtype=bool)
        m = ts >= self.t_start
        if self.t_stop is not None:
            m &= ts < self.t_stop
        return m

    def _phases(self, ts) -> tuple:
        """(walking (len(ts),), phase (len(ts), 4) in [0, 1) of each contact point, stance
        (len(ts), 4)) at absolute times ``ts``; phase and stance are None when not walking at all."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        walking = self._walking_mask(ts)
        if not walking.any():
            return walking, None, None
        ph = ((ts[:, None] - self.t_start) / self.T + self._off[None, :]) % 1.0
        return walking, ph, (self._a <= ph) & (ph < self._b)

    def contacts(self, ts) -> np.ndarray:
        """(len(ts), 4) 1.0 in stance, 0.0 in swing, at absolute times ``ts`` [s]."""
        walking, _, stance = self._phases(ts)
        out = np.ones((len(walking), NC))
        if stance is not None:
            out[walking] = stance[walking].astype(float)
        return out

    def heights(self, ts) -> np.ndarray:
        """(len(ts), 4) contact height references [m] at absolute times ``ts``: a raised cosine
        over each swing, 0 in stance."""
        walking, ph, stance = self._phases(ts)
        if stance is None:
            return np.zeros((len(walking), NC))
        s = ((ph - self._b) % 1.0) / (1.0 - (self._b - self._a))
        swing = ~stance & walking[:, None]
        return np.where(swing, 0.5 * self.cfg.swing_height * (1.0 - np.cos(2.0 * np.pi * s)), 0.0)

    def contact(self, t: float) -> np.ndarray:
        """(4,) 1.0 in stance, 0.0 in swing, at absolute time ``t`` [s]."""
        return self.contacts([t])[0]

    def height(self, t: float) -> np.ndarray:
        """(4,) contact height references [m] at absolute time ``t``."""
        return self.heights([t])[0]

    def switch_times(self, t0: float, t1: float) -> list[float]:
        """Sorted absolute times of contact changes in (t0, t1)."""
        if self.t_start is None:
            return []
        times = set()
        T = self.T
        for off, a, b in self.win:
            for edge in (a, b):
                # times where phase == edge: t = t_start + (edge - off + m) T
                m0 = math.floor((t0 - self.t_start) / T + off - edge) - 1
                for m in range(m0, m0 + int((t1 - t0) / T) + 3):
                    t = self.t_start + (edge - off + m) * T
                    if t0 < t < t1 and self._walking_at(t - 1e-12):
                        times.add(round(t, 12))
        if self.t_stop is not None and t0 < self.t_stop < t1:
            times.add(round(self.t_stop, 12))
        return sorted(times)


def knot_times(gait: Gait, t0: float, n: int, dt: float) -> np.ndarray:
    """(n + 1,) knot times relative to ``t0`` [s] with contact switches snapped onto knots."""
    knots = np.arange(n + 1) * dt
    taken = set()
    min_dt = gait.cfg.min_dt_fraction * dt
    for ts in gait.switch_times(t0, t0 + n * dt):
        s = ts - t0
        k = int(round(s / dt))
        if k <= 0 or k >= n or k in taken:
            continue
        trial = knots.copy()
        trial[k] = s
        if np.all(np.diff(trial) >= min_dt):
            knots = trial
            taken.add(k)
    return knots


@dataclass(frozen=True)
class Schedule:
    """What the NMPC needs from the gait over one horizon."""

    knots_s: np.ndarray      #: (N+1,) relative knot times [s]
    dt: np.ndarray           #: (N,) interval lengths [s]
    contact: np.ndarray      #: (N, 4) stance (1) / swing (0) on interval k (k < N)
    height: np.ndarray       #: (N+1, 4) contact height references at the knots [m]


def schedule(gait: Gait, t0: float, n: int, dt: float) -> Schedule:
    knots = knot_times(gait, t0, n, dt)
    mids = t0 + 0.5 * (knots[:-1] + knots[1:])
    contact = gait.contacts(mids)
    height = gait.heights(t0 + knots)
    # a contact in stance on the interval that ends or starts at a knot is on the ground there
    down = np.zeros((n + 1, NC), dtype=bool)
    down[:n] |= contact > 0
    down[1:] |= contact > 0
    height[down] = 0.0
    return Schedule(knots, np.diff(knots), contact, height)
