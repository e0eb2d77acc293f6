"""The nominal standing pose and two kinematic helpers, computed with MuJoCo (pure).

Nominal stance (:func:`nominal_qpos`), MuJoCo qpos (25,) = [p, quat (w, x, y, z), q_j]:

- base upright (quaternion identity) at x = y = 0;
- legs: hip_yaw = hip_abad = 0. The hip frames of the model are rotated about the base y axis
  by -10 deg (hip_yaw), +25 deg (hip_abad) and -15 deg (upper leg); these cancel, so at zero
  yaw and ab/ad the hip pitch, knee and ankle axes are all the base y axis and the foot is flat
  (parallel to the base) exactly when hip_pitch + knee + ankle = 0.
  knee = ``stance.knee``, ankle = -(hip_pitch + knee), and hip_pitch is the root of
  "whole-body CoM x = mean x of the four contact sites" (CoM over the middle of the support
  polygon), found by bracketing on a grid and ``scipy.optimize.brentq``;
- base height such that the four contact sites (heel and toe of each foot) are at z = 0; a
  contact sphere (radius 0.01 m, centred 0.01 m above its site) then just touches the floor;
- arms: shoulder_pitch = 0, shoulder_abad = ``stance.shoulder_abad`` on both sides,
  shoulder_yaw = 0, elbow = ``stance.elbow``. The right arm's ab/ad axis is mirrored in the
  model (-x instead of +x), so the same positive value abducts (moves the hand outward) on both
  sides; ``tests/test_robot_model.py`` checks this on the model.

The model's mass distribution is not exactly left/right symmetric (the source's torso CoM is at
y = +0.935 mm), so at this pose the CoM is ~0.3 mm to the left of the support polygon's centre
line; the pose keeps the base at y = 0 and does not correct this.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from shared.config import StanceConfig
from shared.errors import WbmpcError
from shared.robot.layout import CONTACTS, FEET, JOINT_NAMES, NQ, POSITION_LOWER, POSITION_UPPER
from shared.robot.model import mujoco_model

__all__ = ["nominal_qpos", "contact_positions", "com"]

_SIDES = ("left", "right")
_GRID = 57            #: samples of the hip pitch interval used to bracket the CoM root
_FLAT_TOL = 1e-9      #: [m] largest contact-site height error accepted for the result


def _jidx(name: str) -> int:
    """Index of joint ``name`` in the joint part of qpos (qpos[7 + i])."""
    return JOINT_NAMES.index(name)


def _site_ids(m: mujoco.MjModel) -> list[int]:
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in CONTACTS]


def _check_qpos(qpos: np.ndarray) -> np.ndarray:
    q = np.asarray(qpos, dtype=float)
    if q.shape != (NQ,):
        raise WbmpcError(f"qpos must have shape ({NQ},), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise WbmpcError("qpos contains a non-finite value")
    return q


def _kinematics(m: mujoco.MjModel, d: mujoco.MjData, qpos: np.ndarray) -> None:
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)


def contact_positions(qpos: np.ndarray) -> np.ndarray:
    """World positions of the contact sites in ``layout.CONTACTS`` order.

    Args:
        qpos: MuJoCo configuration (25,) [m, -, rad].
    Returns:
        (4, 3) positions [m] of left_toe, left_heel, right_toe, right_heel.
    """
    q = _check_qpos(qpos)
    m = mujoco_model()
    d = mujoco.MjData(m)
    _kinematics(m, d, q)
    return np.array([d.site_xpos[i] for i in _site_ids(m)])


def com(qpos: np.ndarray) -> np.ndarray:
    """Whole-body centre of mass in the world frame.

    Args:
        qpos: MuJoCo configuration (25,) [m, -, rad].
    Returns:
        (3,) CoM position [m].
    """
    q = _check_qpos(qpos)
    m = mujoco_model()
    d = mujoco.MjData(m)
    _kinematics(m, d, q)
    return d.subtree_com[0].copy()  # body 0 (world) subtree = the whole robot


def _in_range(label: str, value: float, joint: str) -> None:
    lo, hi = POSITION_LOWER[_jidx(joint)], POSITION_UPPER[_jidx(joint)]
    if not math.isfinite(value):
        raise WbmpcError(f"infeasible stance: {label} = {value!r} is not a finite number")
    if not lo <= value <= hi:
        raise WbmpcError(f"infeasible stance: {label} = {value} rad is outside the {joint} "
                         f"range [{lo}, {hi}] rad")


def nominal_qpos(stance: StanceConfig) -> np.ndarray:
    """MuJoCo qpos (25,) of the nominal standing pose (see the module docstring).

    Args:
        stance: knee flexion, arm ab/ad and elbow angles [rad].
    Returns:
        (25,) qpos [m, -, rad]: base at (0, 0, h) upright, both feet flat with their four contact
        sites at z = 0, CoM x over the mean x of the contact sites.
    Raises:
        WbmpcError: an angle is outside its joint range, no hip pitch keeps the ankle in range, or
        no hip pitch in that interval puts the CoM over the support polygon's centre.
    """
    knee = float(stance.knee)
    _in_range("stance.knee", knee, "left_knee")
    _in_range("stance.shoulder_abad", float(stance.shoulder_abad), "left_shoulder_abad")
    _in_range("stance.elbow", float(stance.elbow), "left_elbow")

    # hip pitch interval: its own range, and ankle = -(hip_pitch + knee) within the ankle range
    hp_lo = max(POSITION_LOWER[_jidx("left_hip_pitch")], -POSITION_UPPER[_jidx("left_ankle")] - knee)
    hp_hi = min(POSITION_UPPER[_jidx("left_hip_pitch")], -POSITION_LOWER[_jidx("left_ankle")] - knee)
    if hp_lo >= hp_hi:
        raise WbmpcError(f"infeasible stance: with knee = {knee} rad no hip pitch keeps both the "
                         f"hip pitch and the flat-foot ankle angle within their ranges")

    m = mujoco_model()
    d = mujoco.MjData(m)
    sites = _site_ids(m)
    q = np.zeros(NQ)
    q[3] = 1.0  # identity quaternion (w, x, y, z)
    for side in _SIDES:
        q[7 + _jidx(f"{side}_knee")] = knee
        q[7 + _jidx(f"{side}_shoulder_abad")] = stance.shoulder_abad
        q[7 + _jidx(f"{side}_elbow")] = stance.elbow

    def set_hip_pitch(hp: float) -> None:
        for side in _SIDES:
            q[7 + _jidx(f"{side}_hip_pitch")] = hp
            q[7 + _jidx(f"{side}_ankle")] = -(hp + knee)

    def com_offset(hp: float) -> float:
        """CoM x minus mean contact-site x [m] (independent of the base position)."""
        set_hip_pitch(hp)
        _kinematics(m, d, q)
        return float(d.subtree_com[0][0] - np.mean(d.site_xpos[sites, 0]))

    grid = np.linspace(hp_lo, hp_hi, _GRID)
    vals = np.array([com_offset(h) for h in grid])
    brackets = [(grid[i], grid[i + 1]) for i in range(_GRID - 1)
                if vals[i] == 0.0 or vals[i] * vals[i + 1] < 0.0]
    if vals[-1] == 0.0:
        brackets.append((grid[-1], grid[-1]))
    if not brackets:
        raise WbmpcError(
            f"infeasible stance: with knee = {knee} rad no hip pitch in [{hp_lo:.3f}, {hp_hi:.3f}] "
            f"rad puts the CoM over the support polygon (CoM x - mean contact x ranges over "
            f"[{vals.min():.3f}, {vals.max():.3f}] m)")
    from scipy.optimize import brentq      # here: importing scipy.optimize costs every process ~0.5 s
    # several roots: take the one nearest the symmetric crouch hip_pitch = ankle = -knee/2
    a, b = min(brackets, key=lambda ab: abs(0.5 * (ab[0] + ab[1]) + 0.5 * knee))
    hp = a if a == b or com_offset(a) == 0.0 else brentq(com_offset, a, b, xtol=1e-14, rtol=1e-15)
    set_hip_pitch(hp)

    # base height: contact sites at z = 0 (feet flat, so all four are at the same height)
    _kinematics(m, d, q)
    q[2] = -float(np.mean(d.site_xpos[sites, 2]))
    _kinematics(m, d, q)
    z = d.site_xpos[sites, 2]
    if np.max(np.abs(z)) > _FLAT_TOL:
        raise WbmpcError(f"nominal stance: contact sites not level after placing the base "
                         f"(z = {z} m); the model's legs are not as documented")
    for foot in FEET:
        R = d.xmat[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, foot)].reshape(3, 3)
        if np.max(np.abs(R - np.eye(3))) > _FLAT_TOL:
            raise WbmpcError(f"nominal stance: {foot} is not flat; the model's hip frame offsets "
                             f"do not cancel as documented")
    return q
