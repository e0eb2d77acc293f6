"""Loaders of the robot model file for MuJoCo (the plant) and Pinocchio (the planner) (pure).

Both read ``shared.robot.MODEL_PATH`` (``humanoid.xml``); nothing else is read at run time.

- :func:`load_mujoco` / :func:`load_pinocchio` parse the file on every call and return a model
  object owned by the caller (free to modify it, e.g. to randomise link inertias).
- :func:`mujoco_model` / :func:`pinocchio_model` return one cached, shared model per process.
  Treat it as read-only and create your own data object from it
  (``mujoco.MjData(mujoco_model())``, ``pinocchio_model().createData()``); data objects are never
  shared.

Every loader checks that the file matches ``shared.robot.layout`` (sizes and joint order) and
raises :class:`shared.errors.WbmpcError` otherwise.
"""
from __future__ import annotations

import functools

import mujoco
import numpy as np
import pinocchio as pin

from shared.errors import WbmpcError
from shared.robot import MODEL_PATH
from shared.robot.layout import JOINT_NAMES, NQ, NV

__all__ = ["load_mujoco", "load_pinocchio", "mujoco_model", "pinocchio_model"]


def load_mujoco() -> mujoco.MjModel:
    """Parse ``humanoid.xml`` into a new MuJoCo model (caller-owned).

    The model has the free joint ``root`` then the 18 actuated joints in
    ``layout.JOINT_NAMES`` order: ``nq = 25``, ``nv = 24``, ``nu = 18``.
    """
    try:
        m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    except ValueError as e:  # MuJoCo reports XML and compile errors as ValueError
        raise WbmpcError(f"{MODEL_PATH}: MuJoCo cannot load the robot model: {e}") from None
    names = tuple(m.joint(i).name for i in range(m.njnt))
    if (m.nq, m.nv, m.nu) != (NQ, NV, len(JOINT_NAMES)) or names != ("root",) + JOINT_NAMES:
        raise WbmpcError(f"{MODEL_PATH}: MuJoCo model does not match shared.robot.layout: "
                         f"nq={m.nq}, nv={m.nv}, nu={m.nu}, joints={names}")
    return m


def load_pinocchio() -> pin.Model:
    """Parse ``humanoid.xml`` into a new Pinocchio model (caller-owned).

    The free joint ``root`` becomes a free-flyer joint (``q`` has a quaternion x, y, z, w);
    sites become frames, joint ``armature`` is read into ``model.armature`` (nv,).
    """
    try:
        model = pin.buildModelFromMJCF(str(MODEL_PATH))
    except (RuntimeError, ValueError) as e:
        raise WbmpcError(f"{MODEL_PATH}: Pinocchio cannot load the robot model: {e}") from None
    names = tuple(model.names)[1:]  # names[0] is "universe"
    if (model.nq, model.nv) != (NQ, NV) or names != ("root",) + JOINT_NAMES:
        raise WbmpcError(f"{MODEL_PATH}: Pinocchio model does not match shared.robot.layout: "
                         f"nq={model.nq}, nv={model.nv}, joints={names}")
    if not np.all(np.isfinite(model.armature)):
        raise WbmpcError(f"{MODEL_PATH}: Pinocchio read a non-finite armature")
    return model


@functools.cache
def mujoco_model() -> mujoco.MjModel:
    """The process-wide MuJoCo model (read-only by convention; make your own ``MjData``)."""
    return load_mujoco()


@functools.cache
def pinocchio_model() -> pin.Model:
    """The process-wide Pinocchio model (read-only by convention; make your own ``Data``)."""
    return load_pinocchio()
