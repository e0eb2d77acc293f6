"""The robot model file, its two loaders, the coordinate conventions and the nominal stance.

Conventions (shared.robot.conventions):
- MuJoCo qpos = [p (world), quat (w, x, y, z), q_j]; qvel = [v_lin WORLD, omega BODY, qd_j].
- Pinocchio q = [p (world), quat (x, y, z, w), q_j]; v = [v_lin BODY, omega BODY, qd_j].
- Planner q = [p, roll, pitch, yaw, q_j] with R = Rz(yaw) Ry(pitch) Rx(roll);
  v = [v_lin WORLD, omega WORLD, qd_j].
With R the base rotation and T = blockdiag(R, I_3, I_18), qvel_mj = T v_pin; then
M_pin = T^T M_mj T and rnea(q, v_pin, a) = T^T qfrc_bias_mj, where a[:3] = -omega_b x v_b (the
time derivative of the frame change T at zero MuJoCo acceleration), a[3:] = 0.
"""
from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from shared.config import StanceConfig, load_stack_config
from shared.errors import WbmpcError
from shared.robot import conventions as cv
from shared.robot import layout
from shared.robot.model import load_mujoco, load_pinocchio, mujoco_model, pinocchio_model
from shared.robot.stance import com, contact_positions, nominal_qpos

N_RANDOM = 20
TOL = 1e-8
SITES = layout.CONTACTS + ("left_hand", "right_hand")   #: MJCF sites = Pinocchio OP_FRAMEs


@pytest.fixture(scope="module")
def mj() -> mujoco.MjModel:
    return mujoco_model()


@pytest.fixture(scope="module")
def pm() -> pin.Model:
    return pinocchio_model()


@pytest.fixture(scope="module")
def stance() -> StanceConfig:
    return load_stack_config().planner.stance


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _random_mujoco_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random MuJoCo (qpos (25,), qvel (24,)): base anywhere, joints within their ranges."""
    qpos = np.concatenate([rng.uniform(-1.0, 1.0, 3), _random_quat(rng),
                           rng.uniform(layout.POSITION_LOWER, layout.POSITION_UPPER)])
    qvel = rng.normal(scale=2.0, size=layout.NV)
    return qpos, qvel


def _jnt(name: str) -> int:
    return layout.JOINT_NAMES.index(name)


# --------------------------------------------------------------------------- loaders
def test_loaders_return_caller_owned_models_and_cached_shared_ones():
    a, b = load_mujoco(), load_mujoco()
    assert a is not b
    a.body_mass[1] += 1.0                     # a caller may modify its own model ...
    assert b.body_mass[1] == mujoco_model().body_mass[1] != a.body_mass[1]   # ... nobody else sees it
    assert mujoco_model() is mujoco_model()
    p, r = load_pinocchio(), load_pinocchio()
    assert p is not r
    assert pinocchio_model() is pinocchio_model()
    assert p.createData() is not p.createData()


# --------------------------------------------------------------------------- mass and layout
def test_total_mass_in_mujoco_and_pinocchio(mj, pm):
    m_mj = float(np.sum(mj.body_mass))
    m_pin = float(sum(inertia.mass for inertia in pm.inertias))
    for mass in (m_mj, m_pin):
        assert abs(mass - 24.25) / 24.25 < 0.01
        assert abs(mass - layout.TOTAL_MASS) < 1e-9
    assert pin.computeTotalMass(pm) == pytest.approx(layout.TOTAL_MASS, abs=1e-9)


def test_layout_sizes_and_joint_order_match_the_model_file(mj, pm):
    assert (mj.nq, mj.nv, mj.nu) == (layout.NQ, layout.NV, layout.NJ)
    assert (pm.nq, pm.nv) == (layout.NQ, layout.NV)
    assert len(layout.JOINT_NAMES) == layout.NJ
    assert mj.joint(0).name == "root" and mj.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert tuple(mj.joint(i).name for i in range(1, mj.njnt)) == layout.JOINT_NAMES
    assert tuple(pm.names) == ("universe", "root") + layout.JOINT_NAMES
    assert pm.joints[1].shortname() == "JointModelFreeFlyer"
    # qpos / q indices: joint i of JOINT_NAMES lives at 7 + i, its velocity at 6 + i
    for i, name in enumerate(layout.JOINT_NAMES):
        jm = mj.joint(name).id
        assert (mj.jnt_qposadr[jm], mj.jnt_dofadr[jm]) == (7 + i, 6 + i)
        jp = pm.getJointId(name)
        assert (pm.joints[jp].idx_q, pm.joints[jp].idx_v) == (7 + i, 6 + i)
    # actuators drive the joints in the same order
    assert tuple(mj.actuator(i).name for i in range(mj.nu)) == layout.JOINT_NAMES
    assert [mj.joint(int(mj.actuator_trnid[i, 0])).name for i in range(mj.nu)] == list(layout.JOINT_NAMES)
    assert all(mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, c) >= 0 for c in layout.CONTACTS)


def test_layout_limits_match_the_model_file(mj, pm):
    ids = [mj.joint(n).id for n in layout.JOINT_NAMES]
    assert np.all(mj.jnt_limited[ids])
    np.testing.assert_array_equal(mj.jnt_range[ids, 0], layout.POSITION_LOWER)
    np.testing.assert_array_equal(mj.jnt_range[ids, 1], layout.POSITION_UPPER)
    np.testing.assert_array_equal(pm.lowerPositionLimit[7:], layout.POSITION_LOWER)
    np.testing.assert_array_equal(pm.upperPositionLimit[7:], layout.POSITION_UPPER)
    assert np.all(mj.actuator_forcelimited)
    np.testing.assert_array_equal(mj.actuator_forcerange[:, 0], -layout.TORQUE_LIMIT)
    np.testing.assert_array_equal(mj.actuator_forcerange[:, 1], layout.TORQUE_LIMIT)
    # the published effort limits [N m]
    np.testing.assert_array_equal(layout.TORQUE_LIMIT[:9], [34, 34, 72, 144, 68, 34, 34, 34, 55])
    np.testing.assert_array_equal(layout.TORQUE_LIMIT[9:], layout.TORQUE_LIMIT[:9])


def test_actuators_are_the_pd_of_eq_15(mj):
    """gain 1, bias [0, -Kp, -Kd] with Kp, Kd of motor_sim in deploy/config/stack.yaml (50, 2)."""
    ms = load_stack_config().motor_sim
    assert (ms.kp, ms.kd) == (50.0, 2.0)
    assert np.all(mj.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED)
    assert np.all(mj.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    assert np.all(mj.actuator_dyntype == mujoco.mjtDyn.mjDYN_NONE)
    np.testing.assert_array_equal(mj.actuator_gainprm[:, 0], 1.0)
    np.testing.assert_array_equal(mj.actuator_gainprm[:, 1:], 0.0)
    np.testing.assert_array_equal(mj.actuator_biasprm[:, :3], np.tile([0.0, -ms.kp, -ms.kd], (mj.nu, 1)))
    np.testing.assert_array_equal(mj.actuator_biasprm[:, 3:], 0.0)
    np.testing.assert_array_equal(mj.actuator_gear[:, 0], 1.0)
    assert not np.any(mj.actuator_ctrllimited)


def test_pd_actuator_realises_feedforward_plus_pd(mj):
    """ctrl = tau_ff + Kp q_des + Kd qd_des gives tau = tau_ff + Kp (q_des - q) + Kd (qd_des - qd),
    clamped to the force range."""
    rng = np.random.default_rng(3)
    d = mujoco.MjData(mj)
    d.qpos[:], d.qvel[:] = _random_mujoco_state(rng)
    q, qd = d.qpos[7:].copy(), d.qvel[6:].copy()
    q_des = q + rng.normal(scale=0.1, size=layout.NJ)
    q_des[[0, 9]] += 2.0                                  # 100 N m > 34 N m: saturates
    qd_des = rng.normal(size=layout.NJ)
    tau_ff = rng.uniform(-5, 5, layout.NJ)
    kp, kd = 50.0, 2.0
    d.ctrl[:] = tau_ff + kp * q_des + kd * qd_des
    mujoco.mj_forward(mj, d)
    raw = tau_ff + kp * (q_des - q) + kd * (qd_des - qd)
    assert np.any(np.abs(raw) > layout.TORQUE_LIMIT)      # the clamp is exercised ...
    assert np.any(np.abs(raw) < layout.TORQUE_LIMIT)      # ... and so is the linear law
    expected = np.clip(raw, -layout.TORQUE_LIMIT, layout.TORQUE_LIMIT)
    np.testing.assert_allclose(d.actuator_force, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(d.qfrc_actuator[6:], expected, rtol=0, atol=1e-9)


def test_armature_per_joint(mj, pm):
    leg = [0.01188, 0.01188, 0.0198, 0.0792, 0.04752]
    arm = [0.01188] * 4
    expected = np.array(leg + arm + leg + arm)
    np.testing.assert_array_equal(mj.dof_armature[6:], expected)
    np.testing.assert_array_equal(mj.dof_armature[:6], 0.0)
    np.testing.assert_allclose(pm.armature[6:], expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(pm.armature[:6], 0.0)
    # no hidden joint damping or friction
    np.testing.assert_array_equal(mj.dof_damping, 0.0)
    np.testing.assert_array_equal(mj.dof_frictionloss, 0.0)


# --------------------------------------------------------------------------- MuJoCo == Pinocchio
def test_mujoco_and_pinocchio_agree_on_dynamics_and_kinematics(mj, pm):
    """20 random states: mass matrix (with armature), bias forces, frame placements to 1e-8."""
    rng = np.random.default_rng(20240601)
    d = mujoco.MjData(mj)
    pd = pm.createData()
    M_mj = np.zeros((mj.nv, mj.nv))
    site_ids = {n: mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, n) for n in SITES}
    body_ids = {n: mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, n) for n in layout.FEET}
    for _ in range(N_RANDOM):
        qpos, qvel = _random_mujoco_state(rng)
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.ctrl[:] = 0.0
        mujoco.mj_forward(mj, d)
        mujoco.mj_fullM(mj, d, M_mj)

        q, v = cv.mujoco_to_pinocchio(qpos, qvel)
        R = cv.quat_to_rot(*qpos[3:7])
        T = np.eye(layout.NV)
        T[:3, :3] = R
        np.testing.assert_allclose(T @ v, qvel, rtol=0, atol=1e-12)

        M_pin = pin.crba(pm, pd, q).copy()
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        np.testing.assert_allclose(T.T @ M_mj @ T, M_pin, rtol=0, atol=TOL)

        a = np.zeros(layout.NV)
        a[:3] = -np.cross(v[3:6], v[:3])
        tau = pin.rnea(pm, pd, q, v, a)
        np.testing.assert_allclose(T.T @ d.qfrc_bias, tau, rtol=0, atol=TOL)

        pin.framesForwardKinematics(pm, pd, q)
        for name in SITES:
            fid = pm.getFrameId(name, pin.FrameType.OP_FRAME)
            assert fid < pm.nframes, name
            oMf = pd.oMf[fid]
            np.testing.assert_allclose(oMf.translation, d.site_xpos[site_ids[name]], rtol=0, atol=TOL)
            np.testing.assert_allclose(oMf.rotation, d.site_xmat[site_ids[name]].reshape(3, 3),
                                       rtol=0, atol=TOL)
        for name in layout.FEET:
            fid = pm.getFrameId(name, pin.FrameType.BODY)
            assert fid < pm.nframes, name
            oMf = pd.oMf[fid]
            np.testing.assert_allclose(oMf.translation, d.xpos[body_ids[name]], rtol=0, atol=TOL)
            np.testing.assert_allclose(oMf.rotation, d.xmat[body_ids[name]].reshape(3, 3), rtol=0, atol=TOL)
        # whole-body CoM too
        np.testing.assert_allclose(pin.centerOfMass(pm, pd, q), d.subtree_com[0], rtol=0, atol=TOL)


# --------------------------------------------------------------------------- conventions
def test_mujoco_pinocchio_round_trips():
    rng = np.random.default_rng(11)
    for _ in range(N_RANDOM):
        qpos, qvel = _random_mujoco_state(rng)
        q, v = cv.mujoco_to_pinocchio(qpos, qvel)
        np.testing.assert_array_equal(q[3:7], qpos[[4, 5, 6, 3]])   # x, y, z, w
        back = cv.pinocchio_to_mujoco(q, v)
        np.testing.assert_allclose(back[0], qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(back[1], qvel, rtol=0, atol=1e-12)
        # and the other way round, from a Pinocchio state
        q2 = pin.randomConfiguration(pinocchio_model())   # unit quaternion (x, y, z, w)
        v2 = rng.normal(size=layout.NV)
        fwd = cv.pinocchio_to_mujoco(q2, v2)
        again = cv.mujoco_to_pinocchio(*fwd)
        np.testing.assert_allclose(again[0], q2, rtol=0, atol=1e-12)
        np.testing.assert_allclose(again[1], v2, rtol=0, atol=1e-12)


def test_mujoco_planner_round_trips():
    rng = np.random.default_rng(12)
    for _ in range(N_RANDOM):
        qpos, qvel = _random_mujoco_state(rng)
        q, v = cv.mujoco_to_planner(qpos, qvel)
        assert q.shape == (layout.NQ - 1,) and v.shape == (layout.NV,)
        back_q, back_v = cv.planner_to_mujoco(q, v)
        sign = np.sign(qpos[3])           # the planner's quaternion has w >= 0 (same rotation)
        np.testing.assert_allclose(back_q[3:7], sign * qpos[3:7], rtol=0, atol=1e-12)
        np.testing.assert_allclose(back_q[[0, 1, 2]], qpos[:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(back_q[7:], qpos[7:], rtol=0, atol=1e-12)
        np.testing.assert_allclose(back_v, qvel, rtol=0, atol=1e-12)
        # from a planner state (pitch inside (-pi/2, pi/2), the unique range of rot_to_rpy)
        rpy = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)])
        qp = np.concatenate([rng.uniform(-1, 1, 3), rpy,
                             rng.uniform(layout.POSITION_LOWER, layout.POSITION_UPPER)])
        vp = rng.normal(size=layout.NV)
        again = cv.mujoco_to_planner(*cv.planner_to_mujoco(qp, vp))
        np.testing.assert_allclose(again[0], qp, rtol=0, atol=1e-12)
        np.testing.assert_allclose(again[1], vp, rtol=0, atol=1e-12)


def test_rpy_and_quaternion_rotations():
    rng = np.random.default_rng(13)
    for _ in range(N_RANDOM):
        R = cv.quat_to_rot(*_random_quat(rng))
        np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=1e-12)
        np.testing.assert_allclose(cv.rpy_to_rot(cv.rot_to_rpy(R)), R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cv.quat_to_rot(*cv.rot_to_quat(R)), R, rtol=0, atol=1e-12)
        roll, pitch, yaw = cv.rot_to_rpy(R)
        rx = pin.rpy.rpyToMatrix(roll, 0.0, 0.0)
        ry = pin.rpy.rpyToMatrix(0.0, pitch, 0.0)
        rz = pin.rpy.rpyToMatrix(0.0, 0.0, yaw)
        np.testing.assert_allclose(rz @ ry @ rx, R, rtol=0, atol=1e-12)   # R = Rz(yaw) Ry(pitch) Rx(roll)
        # MuJoCo's own quaternion -> matrix
        quat = _random_quat(rng)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        np.testing.assert_allclose(cv.quat_to_rot(*quat), mat.reshape(3, 3), rtol=0, atol=1e-12)


def test_planner_base_velocities_are_world_frame(mj):
    """Planner v[:3], v[3:6] = linear and angular velocity of the base frame in world coordinates."""
    rng = np.random.default_rng(14)
    d = mujoco.MjData(mj)
    base = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "base")
    vel = np.zeros(6)
    for _ in range(N_RANDOM):
        qpos, qvel = _random_mujoco_state(rng)
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(mj, d)
        _, v = cv.mujoco_to_planner(qpos, qvel)
        mujoco.mj_objectVelocity(mj, d, mujoco.mjtObj.mjOBJ_XBODY, base, vel, 0)   # (rot, lin), world
        np.testing.assert_allclose(v[3:6], vel[:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(v[:3], vel[3:], rtol=0, atol=1e-12)
        R = d.xmat[base].reshape(3, 3)
        np.testing.assert_allclose(v[3:6], R @ qvel[3:6], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- nominal stance
def test_nominal_stance_feet_flat_on_the_floor_com_centred(mj, stance):
    qpos = nominal_qpos(stance)
    assert qpos.shape == (layout.NQ,)
    d = mujoco.MjData(mj)
    d.qpos[:] = qpos
    mujoco.mj_forward(mj, d)
    # base upright at x = y = 0
    np.testing.assert_array_equal(qpos[:2], 0.0)
    np.testing.assert_array_equal(qpos[3:7], [1.0, 0.0, 0.0, 0.0])
    assert 0.5 < qpos[2] < 0.75
    # four contact sites at z = 0, feet flat
    sites = contact_positions(qpos)
    assert sites.shape == (4, 3)
    np.testing.assert_allclose(sites[:, 2], 0.0, rtol=0, atol=1e-9)
    for foot in layout.FEET:
        np.testing.assert_allclose(d.xmat[mj.body(foot).id].reshape(3, 3), np.eye(3), rtol=0, atol=1e-9)
    # support polygon centred on the base: toes ahead of heels, feet symmetric about y = 0
    assert sites[0, 0] > sites[1, 0] and sites[2, 0] > sites[3, 0]
    np.testing.assert_allclose(np.mean(sites[:, 1]), 0.0, rtol=0, atol=1e-12)
    assert sites[0, 1] > 0.05 and sites[2, 1] < -0.05
    # CoM over the middle of the support polygon
    c = com(qpos)
    np.testing.assert_allclose(c, d.subtree_com[0], rtol=0, atol=1e-12)
    assert abs(c[0] - np.mean(sites[:, 0])) < 1e-6
    # CoM y: the model's mass distribution is not exactly left/right symmetric (source torso CoM
    # y = +0.935 mm): at this pose, with the base at y = 0, the CoM sits 0.305 mm to the left.
    torso_share = mj.body("base").mass[0] * mj.body("base").ipos[1] / np.sum(mj.body_mass)
    assert 0 < c[1] - np.mean(sites[:, 1]) < 1e-3
    assert c[1] == pytest.approx(torso_share, abs=1e-4)
    # joints: as configured, within ranges
    qj = qpos[7:]
    assert np.all(qj >= layout.POSITION_LOWER) and np.all(qj <= layout.POSITION_UPPER)
    for side in ("left", "right"):
        assert qj[_jnt(f"{side}_hip_yaw")] == qj[_jnt(f"{side}_hip_abad")] == 0.0
        assert qj[_jnt(f"{side}_knee")] == stance.knee
        assert qj[_jnt(f"{side}_hip_pitch")] + qj[_jnt(f"{side}_knee")] + qj[_jnt(f"{side}_ankle")] == pytest.approx(0.0, abs=1e-15)
        assert qj[_jnt(f"{side}_shoulder_pitch")] == qj[_jnt(f"{side}_shoulder_yaw")] == 0.0
        assert qj[_jnt(f"{side}_shoulder_abad")] == stance.shoulder_abad
        assert qj[_jnt(f"{side}_elbow")] == stance.elbow
    np.testing.assert_array_equal(qj[:9], qj[9:])        # same angles both sides


def test_nominal_stance_contact_spheres_touch_the_floor(mj, stance):
    d = mujoco.MjData(mj)
    d.qpos[:] = nominal_qpos(stance)
    mujoco.mj_forward(mj, d)
    floor = mj.geom("floor").id
    for name in layout.CONTACTS:
        g = mj.geom(name).id
        assert mj.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE and mj.geom_size[g][0] == 0.01
        dist = mujoco.mj_geomDistance(mj, d, g, floor, 0.1, None)
        assert abs(dist) < 1e-6, (name, dist)
    # the other robot geoms are clear of the floor
    robot = [g for g in range(mj.ngeom) if g != floor and mj.geom_contype[g]
             and mj.geom(g).name not in layout.CONTACTS]
    assert robot
    for g in robot:
        assert mujoco.mj_geomDistance(mj, d, g, floor, 1.0, None) > 0.005, mj.geom(g).name


def test_right_arm_axes_are_mirrored_so_positive_abad_is_outward(mj, stance):
    """Raising shoulder_abad by the same amount on both sides moves both hands outward, symmetrically."""
    q0 = nominal_qpos(stance)
    d = mujoco.MjData(mj)

    def hands(qpos):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(mj, d)
        return d.site("left_hand").xpos.copy(), d.site("right_hand").xpos.copy()

    left0, right0 = hands(q0)
    np.testing.assert_allclose(left0 * [1, -1, 1], right0, rtol=0, atol=1e-9)   # mirror images
    np.testing.assert_array_equal(mj.joint("left_shoulder_abad").axis, [1, 0, 0])
    np.testing.assert_array_equal(mj.joint("right_shoulder_abad").axis, [-1, 0, 0])
    q1 = q0.copy()
    for side in ("left", "right"):
        q1[7 + _jnt(f"{side}_shoulder_abad")] += 0.3
    left1, right1 = hands(q1)
    assert left1[1] > left0[1] + 0.02 and right1[1] < right0[1] - 0.02
    np.testing.assert_allclose(left1 * [1, -1, 1], right1, rtol=0, atol=1e-9)


def test_nominal_stance_follows_the_knee_and_rejects_infeasible_stances(stance):
    crouch = nominal_qpos(StanceConfig(knee=1.2, shoulder_abad=stance.shoulder_abad, elbow=stance.elbow))
    assert crouch[2] < nominal_qpos(stance)[2] - 0.03
    sites = contact_positions(crouch)
    np.testing.assert_allclose(sites[:, 2], 0.0, rtol=0, atol=1e-9)
    assert abs(com(crouch)[0] - np.mean(sites[:, 0])) < 1e-6
    bad = [dict(knee=-0.1), dict(knee=2.5), dict(knee=float("nan")),
           dict(shoulder_abad=2.7), dict(elbow=0.5)]
    for change in bad:
        fields = dict(knee=stance.knee, shoulder_abad=stance.shoulder_abad, elbow=stance.elbow) | change
        with pytest.raises(WbmpcError, match="infeasible stance"):
            nominal_qpos(StanceConfig(**fields))


def test_kinematic_helpers_reject_bad_qpos():
    with pytest.raises(WbmpcError, match="shape"):
        com(np.zeros(24))
    with pytest.raises(WbmpcError, match="non-finite"):
        contact_positions(np.full(layout.NQ, np.nan))
