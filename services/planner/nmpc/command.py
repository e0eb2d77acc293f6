"""The velocity command as the NMPC's references follow it: reached at bounded accelerations (pure).

The cost tracks a planar base velocity and a yaw rate at every knot. Taken as the command itself
from knot 1 on, a step of the command (0 -> 0.5 m/s at the start of a walk) is a step of the
reference: the first plans after it ask for the whole change at once, their constraint violation
jumps by two orders of magnitude (~10^3 after the line search, in process), the line search
backtracks, and the whole-body plans swing the arms at up to 17 rad/s to make the momentum. The
ramp moves the references towards the command at ``accel`` [m/s^2] (planar, as a vector) and
``yaw_accel`` [rad/s^2]:

- between plans, the ramp's own value (heading frame: v_x, v_y, w_z) follows the command at those
  rates over the time from one plan's start to the next's (``update``);
- over a plan's horizon the references continue the ramp from that value (``profile``), so a plan
  sees the whole change it is heading for, spread over the time the limits give it.

A limit of 0 turns the ramp off for that part: the reference is the command (the earlier
behaviour). The ramp starts at rest (a new or reset planner: the robot is standing or held).
"""
from __future__ import annotations

import numpy as np

from shared.errors import ConfigError


class CommandRamp:
    """The references' velocity command (heading frame), moving towards the command at bounded rates."""

    def __init__(self, accel: float, yaw_accel: float):
        if accel < 0 or yaw_accel < 0:
            raise ConfigError(f"CommandRamp: accelerations must be >= 0, got {accel}, {yaw_accel}")
        self.accel, self.yaw_accel = float(accel), float(yaw_accel)
        self.reset()

    def reset(self) -> None:
        self.v = np.zeros(3)          #: (v_x, v_y, w_z) of the ramp at ``t``
        self.t: float | None = None   #: time of the last update [s]

    @staticmethod
    def _toward(value: np.ndarray, goal: np.ndarray, step) -> np.ndarray:
        """``value`` moved towards ``goal`` by at most ``step`` (Euclidean; ``step`` may be an array
        of steps: one row per step)."""
        d = goal - value
        n = float(np.linalg.norm(d))
        step = np.asarray(step, dtype=float)
        if n == 0.0:
            return np.broadcast_to(value, step.shape + value.shape).copy()
        frac = np.minimum(step / n, 1.0)
        return value + frac[..., None] * d

    def update(self, t: float, cmd: tuple[float, float, float]) -> np.ndarray:
        """Advance the ramp to time ``t`` [s] (a plan's start) towards ``cmd`` = (v_x, v_y, w_z);
        returns its value there. A time before the last one (a clock that went back) restarts it."""
        goal = np.asarray(cmd, dtype=float)
        h = 0.0 if self.t is None or t < self.t else t - self.t
        self.t = t
        step = np.inf if self.accel == 0.0 else self.accel * h          # (a limit of 0: no ramp)
        self.v[:2] = self._toward(self.v[:2], goal[:2], step)
        step = np.inf if self.yaw_accel == 0.0 else self.yaw_accel * h
        self.v[2] += np.clip(goal[2] - self.v[2], -step, step)
        return self.v.copy()

    def profile(self, t_rel: np.ndarray, cmd: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Over the horizon, ``t_rel`` [s] after the last update: (v_xy (K, 2) heading frame, w_z (K,),
        yaw (K,): the yaw rate integrated from 0)."""
        t_rel = np.asarray(t_rel, dtype=float)
        goal = np.asarray(cmd, dtype=float)
        if self.accel == 0.0:
            vxy = np.tile(goal[:2], (len(t_rel), 1))
        else:
            vxy = self._toward(self.v[:2], goal[:2], self.accel * t_rel)
        w0, dw = self.v[2], goal[2] - self.v[2]
        if self.yaw_accel == 0.0 or dw == 0.0:
            wz = np.full(len(t_rel), goal[2])
            yaw = goal[2] * t_rel
        else:
            ramp_t = abs(dw) / self.yaw_accel                 # until the command is reached
            s = np.sign(dw) * self.yaw_accel
            tr = np.minimum(t_rel, ramp_t)
            wz = w0 + s * tr
            yaw = w0 * t_rel + s * (0.5 * tr * tr + ramp_t * (t_rel - tr))
        return vxy, wz, yaw
