"""Names, sizes and limits of the robot, in the order of the model file (pure constants).

Joint order (as in the MIT Humanoid description): left leg hip_yaw, hip_abad, hip_pitch, knee,
ankle; left arm shoulder_pitch, shoulder_abad, shoulder_yaw, elbow; then the same for the right.
The model file ``humanoid.xml`` is the source of truth; ``tests/test_robot_model.py`` holds these
constants equal to it.
"""
from __future__ import annotations

import numpy as np

_LEG = ("hip_yaw", "hip_abad", "hip_pitch", "knee", "ankle")
_ARM = ("shoulder_pitch", "shoulder_abad", "shoulder_yaw", "elbow")
JOINT_NAMES: tuple[str, ...] = tuple(
    f"{side}_{j}" for side in ("left", "right") for j in _LEG + _ARM)

NJ = 18          #: actuated joints
NQ = 7 + NJ      #: MuJoCo / Pinocchio configuration size (free flyer with quaternion)
NV = 6 + NJ      #: velocity size

#: contact points (heel and toe of each foot), order used by every force array
CONTACTS: tuple[str, ...] = ("left_toe", "left_heel", "right_toe", "right_heel")
NC = len(CONTACTS)
FEET: tuple[str, ...] = ("left_foot", "right_foot")

_EFFORT = {"hip_yaw": 34.0, "hip_abad": 34.0, "hip_pitch": 72.0, "knee": 144.0, "ankle": 68.0,
           "shoulder_pitch": 34.0, "shoulder_abad": 34.0, "shoulder_yaw": 34.0, "elbow": 55.0}
_VELOCITY = {"hip_yaw": 48.0, "hip_abad": 48.0, "hip_pitch": 40.0, "knee": 20.0, "ankle": 24.0,
             "shoulder_pitch": 48.0, "shoulder_abad": 48.0, "shoulder_yaw": 48.0, "elbow": 30.0}
_RANGE = {"hip_yaw": (-0.8, 0.8), "hip_abad": (-0.5, 0.8), "hip_pitch": (-2.0, 1.2),
          "knee": (0.0, 2.4), "ankle": (-1.5, 1.5), "shoulder_pitch": (-2.6, 2.6),
          "shoulder_abad": (-0.2, 2.6), "shoulder_yaw": (-1.6, 1.6), "elbow": (-2.6, 0.1)}


def _kind(name: str) -> str:
    return name.split("_", 1)[1]


#: (18,) torque limits [N m]
TORQUE_LIMIT = np.array([_EFFORT[_kind(n)] for n in JOINT_NAMES])
#: (18,) joint velocity limits [rad/s]
VELOCITY_LIMIT = np.array([_VELOCITY[_kind(n)] for n in JOINT_NAMES])
#: (18,) lower and upper joint position limits [rad]
POSITION_LOWER = np.array([_RANGE[_kind(n)][0] for n in JOINT_NAMES])
POSITION_UPPER = np.array([_RANGE[_kind(n)][1] for n in JOINT_NAMES])
for _a in (TORQUE_LIMIT, VELOCITY_LIMIT, POSITION_LOWER, POSITION_UPPER):
    _a.setflags(write=False)

TOTAL_MASS = 24.253612   #: [kg], sum of the link masses in the model file
