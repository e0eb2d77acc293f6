"""Conversions between the coordinate conventions of MuJoCo, Pinocchio and the planner (pure numpy).

- MuJoCo qpos: [p, quat (w, x, y, z), q_j]; qvel: [v_lin world, omega base frame, q_dot_j].
- Pinocchio q: [p, quat (x, y, z, w), q_j]; v: [v_lin base frame, omega base frame, q_dot_j].
- Planner q: [p, Theta = (roll, pitch, yaw), q_j] with R = Rz(yaw) Ry(pitch) Rx(roll);
  v: [v_lin world, omega world, q_dot_j].
"""
from __future__ import annotations

import numpy as np


def quat_to_rot(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    n = qw * qw + qx * qx + qy * qy + qz * qz
    s = 2.0 / n
    return np.array([
        [1 - s * (qy * qy + qz * qz), s * (qx * qy - qz * qw), s * (qx * qz + qy * qw)],
        [s * (qx * qy + qz * qw), 1 - s * (qx * qx + qz * qz), s * (qy * qz - qx * qw)],
        [s * (qx * qz - qy * qw), s * (qy * qz + qx * qw), 1 - s * (qx * qx + qy * qy)]])


def rot_to_rpy(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll); pitch in [-pi/2, pi/2]."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def rpy_to_rot(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0."""
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def mujoco_to_pinocchio(qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo (qpos, qvel) -> Pinocchio (q, v)."""
    q = np.array(qpos, dtype=float)
    q[3:7] = [qpos[4], qpos[5], qpos[6], qpos[3]]
    R = quat_to_rot(*qpos[3:7])
    v = np.array(qvel, dtype=float)
    v[:3] = R.T @ qvel[:3]
    return q, v


def pinocchio_to_mujoco(q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio (q, v) -> MuJoCo (qpos, qvel)."""
    qpos = np.array(q, dtype=float)
    qpos[3:7] = [q[6], q[3], q[4], q[5]]
    R = quat_to_rot(*qpos[3:7])
    qvel = np.array(v, dtype=float)
    qvel[:3] = R @ v[:3]
    return qpos, qvel


def mujoco_to_planner(qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo (qpos, qvel) -> planner (q, v) with Euler ZYX and world-frame base velocities."""
    R = quat_to_rot(*qpos[3:7])
    q = np.concatenate([qpos[:3], rot_to_rpy(R), qpos[7:]])
    v = np.concatenate([qvel[:3], R @ qvel[3:6], qvel[6:]])
    return q, v


def planner_to_mujoco(q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planner (q, v) -> MuJoCo (qpos, qvel)."""
    R = rpy_to_rot(q[3:6])
    qpos = np.concatenate([q[:3], rot_to_quat(R), q[6:]])
    qvel = np.concatenate([v[:3], R.T @ v[3:6], v[6:]])
    return qpos, qvel


def heading_velocity(qpos, qvel) -> tuple[float, float, float]:
    """Base (v_x, v_y) in the heading (yaw) frame [m/s] and world yaw rate w_z [rad/s] of one
    MuJoCo state (world-frame linear, body-frame angular free-joint velocity)."""
    R = quat_to_rot(*qpos[3:7])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return (float(c * qvel[0] + s * qvel[1]), float(-s * qvel[0] + c * qvel[1]),
            float((R @ qvel[3:6])[2]))
