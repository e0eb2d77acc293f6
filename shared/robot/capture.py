"""Instantaneous capture point of a measured state and its distance to the support polygon's edge
(pure: numpy, Pinocchio).

The linear inverted pendulum of the centre of mass c comes to rest over
xi = c_xy + v_c,xy / omega, omega = sqrt(g / z), z the CoM's height above the mean contact point.
A standing robot whose xi has left the convex hull of its contact points (or comes within a margin
of its edge) cannot stop by leaning alone: it must step (``Gait.update``'s ``capture_margin``).
A trigger on the base's speed instead missed a backward push, which tipped the robot onto its
heels while the base moved at only 0.08-0.13 m/s; the capture point did not. The interpolator's
stance hold uses it too (a capture step when a walk stopped by a dead planner cannot be braked in
the stance), so it lives here, on Pinocchio coordinates; ``services/planner/nmpc/capture.py`` takes
the planner's.
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from shared.robot.layout import CONTACTS
from shared.robot.model import pinocchio_model


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Vertices (k, 2) of the convex hull of ``points`` (n, 2), counter-clockwise (monotone chain)."""
    pts = sorted(map(tuple, np.asarray(points, dtype=float)))
    if len(pts) <= 2:
        return np.array(pts)

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(half(pts) + half(reversed(pts)))


def signed_distance(p: np.ndarray, hull: np.ndarray) -> float:
    """Distance [m] from ``p`` (2,) to the edge of the convex polygon ``hull`` (k >= 3, ccw):
    positive inside, negative outside."""
    p = np.asarray(p, dtype=float)
    a, b = hull, np.roll(hull, -1, axis=0)
    e = b - a
    length = np.hypot(e[:, 0], e[:, 1])
    # signed distance to each edge's line, positive on the inner (left) side
    inner = (e[:, 0] * (p[1] - a[:, 1]) - e[:, 1] * (p[0] - a[:, 0])) / length
    if np.all(inner >= 0):
        return float(inner.min())
    s = np.clip(np.einsum("ij,ij->i", p - a, e) / length ** 2, 0.0, 1.0)
    nearest = a + s[:, None] * e
    return -float(np.min(np.hypot(*(p - nearest).T)))


class CapturePoint:
    """xi and its margin in the support polygon of the four contact points, from a planner state."""

    def __init__(self):
        self.model = pinocchio_model()
        self.data = self.model.createData()
        self.frame_ids = [self.model.getFrameId(c) for c in CONTACTS]
        self.g = float(np.linalg.norm(self.model.gravity.linear))

    def pinocchio(self, q_pin: np.ndarray, v_pin: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """(xi (2,) [m, world], its signed distance to the edge of the contacts' hull [m], the
        offset xi - c_xy = v_c,xy / omega (2,) [m, world]) for the Pinocchio state (q (25,),
        v (24,)); every contact point is taken as in support (the robot stands)."""
        m, d = self.model, self.data
        pin.centerOfMass(m, d, q_pin, v_pin)
        pin.updateFramePlacements(m, d)           # the joint placements of centerOfMass' forward pass
        pts = np.array([d.oMf[f].translation for f in self.frame_ids])
        c, vc = d.com[0], d.vcom[0]
        z = max(float(c[2] - pts[:, 2].mean()), 1e-3)
        offset = vc[:2] / math.sqrt(self.g / z)
        xi = c[:2] + offset
        return xi, signed_distance(xi, convex_hull(pts[:, :2])), offset

    @staticmethod
    def lead(yaw: float, offset: np.ndarray) -> str:
        """The foot that steps first for a capture ``offset`` (2,) [m, world] and a base heading
        ``yaw`` [rad]: the one on the side the body moves to (the other would cross in front of it)."""
        return "left" if -math.sin(yaw) * offset[0] + math.cos(yaw) * offset[1] > 0 else "right"
