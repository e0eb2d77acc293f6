"""The capture point (``shared.robot.capture``) of a state in the planner's coordinates (pure)."""
from __future__ import annotations

import numpy as np

from shared.robot.capture import CapturePoint as _CapturePoint
from shared.robot.capture import convex_hull, signed_distance
from services.planner.nmpc.model import planner_to_pinocchio

__all__ = ["CapturePoint", "convex_hull", "signed_distance"]


class CapturePoint(_CapturePoint):
    def __call__(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """:meth:`pinocchio` of the planner state (q, v)."""
        return self.pinocchio(*planner_to_pinocchio(q, v))
