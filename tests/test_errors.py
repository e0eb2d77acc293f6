"""Errors a user (a model file, a config, a QP handed to a solver) can cause are project errors
(shared/errors.py) with a message naming what is wrong, so the services' entry point catches them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from shared.config import load_stack_config
from shared.errors import ConfigError, FormulationError, ModelError, WbmpcError
from services.planner.nmpc.gait import Gait
from services.planner.nmpc.model import CasadiRobot
from services.planner.qp.stagewise import StagewiseQP
from qp_helpers import random_qp


def test_every_project_error_is_a_wbmpc_error():
    for cls in (ConfigError, FormulationError, ModelError):
        assert issubclass(cls, WbmpcError)


def test_a_robot_model_without_a_free_flyer_is_a_model_error():
    with pytest.raises(ModelError, match="joint 1 must be a free flyer"):
        CasadiRobot(pin.buildSampleModelManipulator())


def test_an_unknown_contact_frame_is_a_model_error_listing_the_frames():
    with pytest.raises(ModelError, match=r"unknown frame 'no_such_site'; frames of the model: .*left_toe"):
        CasadiRobot(contacts=("no_such_site",))


def test_a_gait_duty_outside_its_range_is_a_config_error():
    gait = load_stack_config().planner.nmpc.gait
    with pytest.raises(ConfigError, match=r"planner.nmpc.gait.duty = 1.5: out of range; valid range \(0.5, 1\)"):
        Gait(dataclasses.replace(gait, duty=1.5))


def test_inconsistent_stagewise_qp_is_a_formulation_error_naming_the_block():
    qp = random_qp(np.random.default_rng(0), N=4, nx=3, nu=2, m=2)
    bad_B = list(qp.B)
    bad_B[2] = np.zeros((4, 2))
    with pytest.raises(FormulationError, match="stage 2: A must be"):
        StagewiseQP(qp.x0, qp.A, bad_B, qp.c, qp.C, qp.D, qp.lo, qp.up, qp.H, qp.h)
    lo = list(qp.lo)
    lo[1] = qp.up[1] + 1.0
    with pytest.raises(FormulationError, match="stage 1: lo > up"):
        StagewiseQP(qp.x0, qp.A, qp.B, qp.c, qp.C, qp.D, lo, qp.up, qp.H, qp.h)
    with pytest.raises(FormulationError, match="must have N blocks"):
        StagewiseQP(qp.x0, qp.A, qp.B[:-1], qp.c, qp.C, qp.D, qp.lo, qp.up, qp.H, qp.h)
