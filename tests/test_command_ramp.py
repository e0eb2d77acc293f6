"""The NMPC's references ramp to the velocity command (services/planner/nmpc/command.py)."""
import numpy as np
import pytest

from shared.errors import ConfigError
from services.planner.nmpc.command import CommandRamp


def test_the_ramp_reaches_the_command_at_its_acceleration_planar_as_a_vector():
    r = CommandRamp(1.0, 2.0)
    assert np.allclose(r.update(0.0, (0.3, 0.4, 1.0)), 0.0)          # starts at rest
    v = r.update(0.1, (0.3, 0.4, 1.0))
    assert np.allclose(v[:2], [0.06, 0.08])                          # |dv| = 1 m/s^2 x 0.1 s, along the command
    assert v[2] == pytest.approx(0.2)
    v = r.update(0.6, (0.3, 0.4, 1.0))
    assert np.allclose(v, [0.3, 0.4, 1.0])                           # reached and held
    v = r.update(0.7, (0.0, 0.0, -1.0))                              # a new command: from where it is
    assert np.allclose(v[:2], [0.24, 0.32]) and v[2] == pytest.approx(0.8)


def test_a_clock_that_goes_back_does_not_move_the_ramp_and_reset_brings_it_to_rest():
    r = CommandRamp(1.0, 2.0)
    r.update(1.0, (0.5, 0.0, 0.0))
    r.update(1.2, (0.5, 0.0, 0.0))
    v = r.update(0.5, (0.5, 0.0, 0.0))                               # back in time: no step
    assert np.allclose(v, [0.2, 0.0, 0.0])
    r.reset()
    assert np.allclose(r.update(2.0, (0.5, 0.0, 0.0)), 0.0)


def test_the_profile_continues_the_ramp_over_the_horizon_with_the_yaw_integrated():
    r = CommandRamp(1.0, 2.0)
    r.update(0.0, (0.5, 0.0, 1.0))
    t = np.linspace(0.025, 0.8, 32)
    vxy, wz, yaw = r.profile(t, (0.5, 0.0, 1.0))
    assert np.allclose(vxy[:, 0], np.minimum(t, 0.5)) and np.allclose(vxy[:, 1], 0.0)
    assert np.allclose(wz, np.minimum(2.0 * t, 1.0))
    fine = np.linspace(0.0, 0.8, 80001)                               # yaw = the integral of w_z
    w_fine = np.minimum(2.0 * fine, 1.0)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (w_fine[1:] + w_fine[:-1]) * np.diff(fine))])
    assert np.allclose(yaw, np.interp(t, fine, integral), atol=1e-8)
    r.update(0.3, (0.5, 0.0, 1.0))                                    # from the ramp's value at 0.3 s
    vxy, wz, _ = r.profile(np.array([0.0, 0.1, 0.5]), (0.5, 0.0, 1.0))
    assert np.allclose(vxy[:, 0], [0.3, 0.4, 0.5]) and np.allclose(wz, [0.6, 0.8, 1.0])


def test_a_zero_limit_is_a_step_to_the_command():
    r = CommandRamp(0.0, 0.0)
    assert np.allclose(r.update(0.0, (0.5, -0.2, 1.0)), [0.5, -0.2, 1.0])
    vxy, wz, yaw = r.profile(np.array([0.025, 0.5]), (0.5, -0.2, 1.0))
    assert np.allclose(vxy, [[0.5, -0.2], [0.5, -0.2]]) and np.allclose(wz, 1.0)
    assert np.allclose(yaw, [0.025, 0.5])
    with pytest.raises(ConfigError):
        CommandRamp(-1.0, 0.0)
