"""Capture point and its margin in the support polygon (services/planner/nmpc/capture.py)."""
import numpy as np
import pinocchio as pin
import pytest

from shared.config import load_stack_config
from shared.robot.conventions import mujoco_to_planner
from shared.robot.stance import contact_positions, nominal_qpos
from services.planner.nmpc.capture import CapturePoint, convex_hull, signed_distance
from services.planner.nmpc.model import euler_rate_map_np, planner_to_pinocchio

CFG = load_stack_config()


def test_hull_and_signed_distance_of_a_square():
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.2, 0.9]], dtype=float)
    h = convex_hull(pts)
    assert {tuple(p) for p in h} == {(0, 0), (1, 0), (1, 1), (0, 1)}
    x, y = h[:, 0], h[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(1.0)   # ccw
    for p, d in (((0.5, 0.5), 0.5), ((0.9, 0.5), 0.1), ((1.5, 0.5), -0.5), ((2, 2), -np.sqrt(2)),
                 ((0.5, -0.25), -0.25), ((0.0, 0.3), 0.0)):
        assert signed_distance(np.array(p), h) == pytest.approx(d, abs=1e-12), p


def _nominal():
    qm = nominal_qpos(CFG.planner.stance)
    return qm, *mujoco_to_planner(qm, np.zeros(len(qm) - 1))


def test_standing_still_the_capture_point_is_the_com_inside_the_feet():
    qm, q, v = _nominal()
    cp = CapturePoint()
    xi, margin, offset = cp(q, v)
    q_pin, _ = planner_to_pinocchio(q, v)
    com = pin.centerOfMass(cp.model, cp.model.createData(), q_pin)
    np.testing.assert_allclose(xi, com[:2], atol=1e-12)
    np.testing.assert_allclose(offset, 0.0, atol=1e-12)
    feet = contact_positions(qm)[:, :2]
    assert margin == pytest.approx(signed_distance(xi, convex_hull(feet)), abs=1e-9)   # the same contact points
    assert 0.03 < margin < 0.15


def test_the_com_velocity_and_the_pendulum_offset():
    _, q, _ = _nominal()
    cp = CapturePoint()
    rng = np.random.default_rng(3)
    v = rng.normal(size=len(q)) * 0.3
    q_pin, v_pin = planner_to_pinocchio(q, v)
    d = cp.model.createData()
    pin.centerOfMass(cp.model, d, q_pin, v_pin)
    eps = 1e-6                                          # the CoM moved along v for eps seconds
    q2 = q.copy()
    q2[:3] += eps * v[:3]
    q2[3:6] += eps * euler_rate_map_np(q[3:6]) @ v[3:6]
    q2[6:] += eps * v[6:]
    com = lambda qq: pin.centerOfMass(cp.model, cp.model.createData(), planner_to_pinocchio(qq, v)[0])
    np.testing.assert_allclose(d.vcom[0], (com(q2) - com(q)) / eps, atol=1e-5)
    xi, _, offset = cp(q, v)
    feet_z = contact_positions(np.concatenate([q_pin[:3], q_pin[[6, 3, 4, 5]], q_pin[7:]]))[:, 2].mean()
    omega = np.sqrt(9.81 / (d.com[0][2] - feet_z))
    np.testing.assert_allclose(xi, d.com[0][:2] + d.vcom[0][:2] / omega, rtol=1e-3)
    np.testing.assert_allclose(offset, d.vcom[0][:2] / omega, rtol=1e-3)


def test_moving_backwards_the_margin_shrinks_and_turns_negative():
    _, q, v0 = _nominal()
    cp = CapturePoint()
    margins = []
    for vx in (0.0, -0.1, -0.2, -0.4):
        v = v0.copy()
        v[0] = vx
        margins.append(cp(q, v)[1])
    assert margins[0] > margins[1] > margins[2] > margins[3]
    assert margins[3] < 0 < margins[0]


def test_the_lead_foot_is_on_the_side_the_body_moves_to():
    assert CapturePoint.lead(0.0, np.array([0.0, 0.05])) == "left"
    assert CapturePoint.lead(0.0, np.array([0.0, -0.05])) == "right"
    assert CapturePoint.lead(np.pi / 2, np.array([0.05, 0.0])) == "right"   # heading +y: +x is its right
    assert CapturePoint.lead(np.pi / 2, np.array([-0.05, 0.0])) == "left"
