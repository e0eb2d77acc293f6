"""motor_sim plant and step: eq. (15) at every physics step, held setpoints, pushes, falls, clock;
the step's setpoint order, timeout fallback and lockstep rule."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.errors import LockstepTimeout, WbmpcError
from shared.messages import Push, Setpoint
from shared.robot.layout import NJ, TORQUE_LIMIT
from shared.robot.stance import nominal_qpos
from services.motor_sim.plant import Plant
from services.motor_sim.step import MotorSimStep


@pytest.fixture(scope="module")
def cfg():
    return load_stack_config()


def make_plant(cfg):
    return Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance))


def test_pd_torque_at_every_physics_step_equals_eq15(cfg):
    """For a scripted setpoint sequence (including saturating ones and kp = 0), the torque MuJoCo
    applied in each physics step equals tau_ff + Kp (q_des - q) + Kd (qd_des - qd) computed from
    that step's own q, qd, clamped to the torque limit, to 1e-9."""
    plant = make_plant(cfg)
    rng = np.random.default_rng(3)
    q0 = plant.q_joints().copy()
    worst = 0.0
    saturated = 0
    for tick in range(60):
        kp = np.full(NJ, 50.0) if tick < 40 else np.zeros(NJ)
        kd = np.full(NJ, 2.0) if tick < 50 else np.full(NJ, 4.0)
        q_des = q0 + rng.normal(0, 0.05, NJ)
        qd_des = rng.normal(0, 0.5, NJ)
        tau_ff = rng.normal(0, 5.0, NJ)
        if tick % 10 == 5:
            tau_ff = tau_ff + 3 * TORQUE_LIMIT * np.sign(rng.normal(size=NJ))   # force the clamp
        plant.set_setpoint(q_des, qd_des, tau_ff, kp, kd)
        for _ in range(plant.substeps):
            q, qd = plant.q_joints().copy(), plant.qd_joints().copy()
            law = np.clip(tau_ff + kp * (q_des - q) + kd * (qd_des - qd), -TORQUE_LIMIT, TORQUE_LIMIT)
            plant.substep()
            applied = plant.d.actuator_force.copy()
            worst = max(worst, float(np.abs(applied - law).max()))
            saturated += int(np.sum(np.abs(law) >= TORQUE_LIMIT - 1e-12))
            # the joint really received it: qfrc_actuator is the actuator force on the dof
            np.testing.assert_allclose(plant.d.qfrc_actuator[6:], applied, atol=1e-9)
    assert worst < 1e-9, worst
    assert saturated > 0, "the sequence was meant to exercise the torque clamp"


def test_setpoint_is_held_between_updates(cfg):
    plant = make_plant(cfg)
    plant.set_setpoint(plant.q_joints() + 0.01, np.zeros(NJ), np.ones(NJ), np.full(NJ, 50.0), np.full(NJ, 2.0))
    ctrl = plant.d.ctrl.copy()
    for _ in range(3):
        plant.step_tick()
        np.testing.assert_array_equal(plant.d.ctrl, ctrl)


def test_clock_advances_one_ms_per_tick(cfg):
    plant = make_plant(cfg)
    assert plant.substeps == 20
    for k in range(1, 6):
        plant.step_tick()
        assert plant.t_ns == k * 1_000_000


def test_push_applies_wrench_for_its_duration_only(cfg):
    plant = make_plant(cfg)
    bid = plant.m.body("base").id
    plant.add_push("base", np.array([0.0, 80.0, 0.0]), np.zeros(3), t_start_ns=2_000_000, duration_s=0.003)
    seen = []
    for _ in range(8):
        for _ in range(plant.substeps):
            t = plant.t_ns
            plant.substep()
            seen.append((t, plant.d.xfrc_applied[bid, 1]))
    on = [t for t, f in seen if f == 80.0]
    off = [t for t, f in seen if f == 0.0]
    assert min(on) == 2_000_000 and max(on) == 5_000_000 - plant.physics_dt_ns
    assert len(on) + len(off) == len(seen)
    # and the push moved the robot sideways
    assert plant.qvel[1] > 1e-3


def test_unknown_push_body_rejected(cfg):
    plant = make_plant(cfg)
    with pytest.raises(WbmpcError, match="valid bodies"):
        plant.add_push("tail", np.ones(3), np.zeros(3), 0, 0.1)


def test_fall_detected_without_torques(cfg):
    plant = make_plant(cfg)
    plant.set_setpoint(np.zeros(NJ), np.zeros(NJ), np.zeros(NJ), np.zeros(NJ), np.zeros(NJ))
    for _ in range(2000):
        plant.step_tick()
        if plant.fell:
            break
    assert plant.fell
    from shared.robot.conventions import quat_to_rot
    tilt = np.arccos(quat_to_rot(*plant.qpos[3:7])[2, 2])
    assert plant.torso_height() < cfg.motor_sim.fall_height or tilt > cfg.motor_sim.fall_tilt


def test_standing_still_does_not_report_fall(cfg):
    plant = make_plant(cfg)
    for _ in range(50):
        plant.step_tick()
    assert not plant.fell


def test_the_physics_cpu_time_is_the_threads_time_inside_mj_step(cfg):
    """``physics_cpu_s`` counts the given clock (the shell's thread CPU clock) over the ticks' mj_step
    calls: more than none, at most the thread's CPU time over the ticks (the bookkeeping around
    mj_step is not in it); without a clock it stays 0."""
    import time
    untimed = make_plant(cfg)
    untimed.step_tick()
    assert untimed.setpoint_figures()["physics_cpu_s"] == 0.0
    plant = Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance), cpu_clock=time.thread_time)
    assert plant.setpoint_figures()["physics_cpu_s"] == 0.0
    c0 = time.thread_time()
    for _ in range(40):
        plant.step_tick()
    spent = time.thread_time() - c0
    f = plant.setpoint_figures()
    assert 0.0 < f["physics_cpu_s"] <= spent


def test_io_dt_must_be_multiple_of_physics_dt(cfg):
    bad = dataclasses.replace(cfg.motor_sim, io_dt=0.00107)
    with pytest.raises(WbmpcError, match="multiple"):
        Plant(bad, nominal_qpos(cfg.planner.stance))


def test_tick_in_one_mujoco_call_equals_substeps_bit_for_bit(cfg):
    """Without pushes a tick is one mj_step call of ``substeps`` steps: the trajectory must be the
    one of ``substeps`` single substep() calls, exactly; a push in force takes the per-step path."""
    fast, slow = make_plant(cfg), make_plant(cfg)
    rng = np.random.default_rng(5)
    q0 = fast.q_joints().copy()
    for tick in range(40):
        sp = (q0 + rng.normal(0, 0.05, NJ), rng.normal(0, 0.3, NJ), rng.normal(0, 3.0, NJ),
              np.full(NJ, 50.0), np.full(NJ, 2.0))
        if tick == 10:
            for p in (fast, slow):
                p.add_push("base", np.array([0.0, 60.0, 0.0]), np.zeros(3), p.t_ns + 500_000, 0.004)
        for p in (fast, slow):
            p.set_setpoint(*sp)
        fast.step_tick()
        for _ in range(slow.substeps):
            slow.substep()
        assert fast.t_ns == slow.t_ns == (tick + 1) * 1_000_000
        np.testing.assert_array_equal(fast.qpos, slow.qpos)
        np.testing.assert_array_equal(fast.qvel, slow.qvel)
    assert abs(fast.qvel[1]) > 1e-3          # the push acted


def test_setpoint_figures_count_new_setpoints_and_latency(cfg):
    plant = make_plant(cfg)
    z = np.zeros(NJ)
    kp, kd = np.full(NJ, 50.0), np.full(NJ, 2.0)
    plant.step_tick()                                  # t = 1 ms: no received setpoint yet
    plant.set_setpoint(plant.q_joints(), z, z, kp, kd, t_ns=0)            # computed from t = 0: 1 tick
    plant.step_tick()
    plant.step_tick()                                  # held: not a new one
    plant.set_setpoint(plant.q_joints(), z, z, kp, kd, t_ns=0)            # 3 ticks late
    plant.set_setpoint(plant.q_joints(), z, z, kp, kd, t_ns=plant.t_ns)   # same tick: 0
    plant.step_tick()
    plant.set_setpoint(plant.q_joints(), z, z, kp, kd, t_ns=-10**9)        # far: last bin
    plant.hold_current()                               # the plant's own hold: not counted
    f = plant.setpoint_figures()
    assert f["ticks"] == 4 and f["ticks_new_setpoint"] == 2
    hist = [f[f"latency_ticks_{k}"] for k in range(len(plant.latency_ticks))]
    assert hist[0] == 1 and hist[1] == 1 and hist[3] == 1 and hist[-1] == 1 and sum(hist) == 4


@pytest.mark.parametrize("tilt", [0.3, 0.99, 1.01, 2.5])
def test_fall_check_uses_the_base_tilt(cfg, tilt):
    """Fall = base z axis tilted more than fall_tilt from the world z axis (or too low)."""
    from shared.robot.conventions import quat_to_rot
    plant = make_plant(cfg)
    axis = np.array([0.6, 0.8, 0.0])
    plant.d.qpos[3:7] = [np.cos(tilt / 2), *(np.sin(tilt / 2) * axis)]
    plant._check_fall()
    ref = np.arccos(np.clip(quat_to_rot(*plant.qpos[3:7])[2, 2], -1, 1))
    assert abs(ref - tilt) < 1e-9
    assert plant.fell == (tilt > cfg.motor_sim.fall_tilt)


# ----------------------------------------------------------------------------- the step's policy
MS = 1_000_000


def setpoint(t_ns, seq, q=None, kp=50.0):
    q = np.zeros(NJ) if q is None else q
    return Setpoint(seq=seq, t_ns=t_ns, plan_seq=0, fallback=False, q_des=q, qd_des=np.zeros(NJ),
                    tau_ff=np.zeros(NJ), kp=np.full(NJ, kp), kd=np.full(NJ, 2.0))


def push(body="base", t_apply_ns=0):
    return Push(seq=0, t_ns=0, t_apply_ns=t_apply_ns, body=body, force=np.array([0.0, 30.0, 0.0]),
                torque=np.zeros(3), duration_s=0.01)


def test_step_states_carry_the_plant_clock_and_their_seq(cfg):
    step = MotorSimStep(cfg, lockstep=True)
    step.end_ns = 3 * MS
    seen = []
    while not step.finished:
        st = step.state()
        seen.append((st.seq, st.t_ns))
        step.tick([setpoint(st.t_ns, st.seq, q=step.plant.q_joints().copy())])
    assert seen == [(0, 0), (1, MS), (2, 2 * MS)] and step.t_ns == 3 * MS
    assert step.counts["setpoints_used"] == 3


def test_step_lockstep_takes_exactly_the_setpoint_for_its_tick(cfg):
    step = MotorSimStep(cfg, lockstep=True)
    with pytest.raises(LockstepTimeout, match="arrived while waiting for t = 0 ns"):
        step.tick([setpoint(MS, 0)])
    with pytest.raises(LockstepTimeout, match="no setpoint for t = 0.000 s"):
        step.tick([])
    assert step.t_ns == 0


def test_step_realtime_keeps_setpoints_in_time_then_seq_order(cfg):
    step = MotorSimStep(cfg, lockstep=False)
    step.tick([setpoint(0, 5)])
    step.tick([setpoint(0, 5), setpoint(0, 4), setpoint(MS, 6)])     # duplicate, old, new
    step.tick([setpoint(2 * MS, 0)])                                 # restarted interpolator: seq 0
    c = step.counts
    assert (c["setpoints_used"], c["setpoints_duplicate"], c["setpoints_old"]) == (3, 1, 1)
    assert step.last_sp.t_ns == 2 * MS and step.last_sp.seq == 0


def test_step_realtime_setpoint_timeout_damps_until_a_new_setpoint(cfg):
    step = MotorSimStep(cfg, lockstep=False)
    timeout_ticks = int(round(cfg.motor_sim.setpoint_timeout_s * 1e3))
    step.tick([setpoint(0, 0, q=step.plant.q_joints().copy())])
    for _ in range(timeout_ticks):                   # up to the timeout the held setpoint stays
        step.tick([])
    assert not step.fallback and step.counts["fallback_ticks"] == 0
    step.tick([])
    step.tick([])
    assert step.fallback and step.counts["setpoint_timeouts"] == 1 and step.counts["fallback_ticks"] == 2
    assert np.all(step.plant.m.actuator_biasprm[:, 1] == 0.0)                         # kp = 0
    assert np.all(step.plant.m.actuator_biasprm[:, 2] == -cfg.interpolator.fallback_kd)
    step.tick([setpoint(step.t_ns, 1, q=step.plant.q_joints().copy())])
    assert not step.fallback and step.counts["setpoint_timeouts"] == 1
    assert np.all(step.plant.m.actuator_biasprm[:, 1] == -50.0)
    notes = [text for _, text in step.notes.drain()]
    assert any("damping fallback" in x for x in notes) and any("resumed" in x for x in notes)


def test_step_pushes_start_at_their_time_and_unknown_bodies_are_counted(cfg):
    step = MotorSimStep(cfg, lockstep=False)
    hold = setpoint(0, 0, q=step.plant.q_joints().copy())
    step.tick([hold], [push(), push("tail"), push(t_apply_ns=5 * MS)])
    assert step.counts["pushes_received"] == 3 and step.counts["pushes_rejected"] == 1
    assert [p.t_start_ns for p in step.plant.pushes] == [0, 5 * MS]      # on receipt: from the tick it came
    assert step.figures()["mode"] == cfg.mode and step.figures()["sim_time_s"] == pytest.approx(0.001)


def test_plant_without_island_discovery_takes_mujocos_steps_bit_for_bit(cfg):
    """The plant switches MuJoCo's constraint-island discovery off (overhead for one robot): with
    the feet in contact and changing setpoints, its trajectory is the one of the same plant with
    island discovery on, exactly."""
    import mujoco

    ours, islands = make_plant(cfg), make_plant(cfg)
    bit = int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
    assert ours.m.opt.disableflags & bit
    islands.m.opt.disableflags &= ~bit
    rng = np.random.default_rng(11)
    q0 = ours.q_joints().copy()
    contacts = 0
    for tick in range(150):
        sp = (q0 + rng.normal(0, 0.03, NJ), rng.normal(0, 0.2, NJ), rng.normal(0, 2.0, NJ),
              np.full(NJ, 400.0), np.full(NJ, 10.0))
        for p in (ours, islands):
            p.set_setpoint(*sp)
            p.step_tick()
        contacts = max(contacts, ours.d.ncon)
        np.testing.assert_array_equal(ours.qpos, islands.qpos)
        np.testing.assert_array_equal(ours.qvel, islands.qvel)
    assert contacts >= 2 and not ours.fell            # it stood on its feet, in contact
    assert np.abs(ours.qpos[7:] - q0).max() > 1e-3     # and the joints moved
