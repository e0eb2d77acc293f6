"""Posture reference of the NMPC for a commanded torso height (pure: MuJoCo kinematics, numpy).

The posture cost pulls the joints towards a reference. With the one nominal stance (knee 0.7 rad,
base at 0.651 m) as reference, a height command is a compromise between the height term and the
posture term: a 0.55 m command settled at 0.618 m (issue 10). So the reference is the nominal
stance *at the commanded height*: the same construction (``shared.robot.stance.nominal_qpos``:
feet flat, CoM over the middle of the feet, arms as configured) with the knee flexion whose base
height is the command. It is tabulated once over the command range on a grid of knee angles and
interpolated linearly in height (the base height is monotonic in the knee flexion).

Reach: with the feet flat the base is at most 0.678 m high (straight knees) and at 0.36 m with
the knee at its 2.4 rad limit; a command above 0.678 m gets the straight-knee posture.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from shared.config import StanceConfig
from shared.errors import WbmpcError
from shared.robot.stance import nominal_qpos


class PostureTable:
    """Joint angles (18,) of the flat-footed, CoM-centred stance whose base height is h.

    Read-only once built (its arrays cannot be written), so one table serves every NMPC of a
    process with that stance: :meth:`of`."""

    @classmethod
    def of(cls, stance: StanceConfig) -> "PostureTable":
        """The table of ``stance``, built once per process (its 49 stances take ~0.35 s: a planner
        rebuilt in the same process, a campaign worker's next configuration, reuse it)."""
        return _table_of(stance)

    def __init__(self, stance: StanceConfig, knee_min: float = 0.0, knee_max: float = 2.4, n: int = 49):
        knees = np.linspace(knee_min, knee_max, n)
        heights, joints = [], []
        for k in knees:
            try:
                q = nominal_qpos(dataclasses.replace(stance, knee=float(k)))
            except WbmpcError:
                continue
            heights.append(q[2])
            joints.append(q[7:])
        h = np.array(heights)
        order = np.argsort(h)
        self.heights = h[order]
        self.joints = np.array(joints)[order]
        if len(self.heights) < 2 or np.any(np.diff(self.heights) <= 0):
            raise WbmpcError("posture table: the stance height is not monotonic in the knee angle")
        self.heights.setflags(write=False)
        self.joints.setflags(write=False)

    @property
    def range(self) -> tuple[float, float]:
        return float(self.heights[0]), float(self.heights[-1])

    def joints_at(self, height: float) -> np.ndarray:
        """(18,) joint angles for base height ``height`` [m] (held at the table's ends)."""
        h = float(np.clip(height, self.heights[0], self.heights[-1]))
        i = int(np.clip(np.searchsorted(self.heights, h) - 1, 0, len(self.heights) - 2))
        a = (h - self.heights[i]) / (self.heights[i + 1] - self.heights[i])
        return (1 - a) * self.joints[i] + a * self.joints[i + 1]


@functools.lru_cache(maxsize=8)
def _table_of(stance: StanceConfig) -> PostureTable:
    return PostureTable(stance)
