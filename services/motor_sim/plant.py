"""The plant: MuJoCo physics of the humanoid with the motor PD law evaluated at every physics step.

Pure core: MuJoCo and numpy only; time is the simulated clock (integer nanoseconds).

The PD law of paper eq. (15), tau_m = tau_ff + Kp (q_des - q) + Kd (qd_des - qd), clamped to the
joint's torque limit, is realised by the model's ``general`` actuators (gain 1, affine bias
[0, -Kp, -Kd], ctrl = tau_ff + Kp q_des + Kd qd_des, forcerange = torque limit), so MuJoCo evaluates
it from each physics step's own q and qd inside ``mj_step``. Setpoints are held between updates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

from shared.config import MotorSimConfig
from shared.errors import WbmpcError
from shared.robot import MODEL_PATH
from shared.robot.collision import SiteDistances, ViolationMonitor
from shared.robot.layout import JOINT_NAMES, NJ


@dataclass(frozen=True)
class ActivePush:
    body_id: int
    force: np.ndarray        #: (3,) world [N]
    torque: np.ndarray       #: (3,) world [N m]
    t_start_ns: int
    t_end_ns: int


LATENCY_BINS = 12


class Plant:
    """MuJoCo plant stepped in 1 ms ticks of ``io_dt / physics_dt`` physics steps."""

    def __init__(self, cfg: MotorSimConfig, qpos0: np.ndarray, qvel0: np.ndarray | None = None,
                 cpu_clock: Callable[[], float] | None = None):
        """``cpu_clock``: the calling thread's CPU clock [s] (the shell's ``time.thread_time``), to
        count the CPU time spent in ``mj_step`` (``physics_cpu_s``); None: not counted (stays 0)."""
        self.cfg = cfg
        self._cpu_clock = cpu_clock
        self.m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.m.opt.timestep = cfg.physics_dt
        # no constraint-island discovery: one robot on a plane is one island whatever MuJoCo finds,
        # so the search is pure overhead at 20 kHz (~7 % of mj_step here); the steps are the same
        # bit for bit (tests/test_motor_sim.py)
        self.m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
        self.d = mujoco.MjData(self.m)
        ratio = cfg.io_dt / cfg.physics_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise WbmpcError(f"io_dt {cfg.io_dt} must be a whole multiple of physics_dt {cfg.physics_dt}")
        self.substeps = int(round(ratio))
        self.physics_dt_ns = int(round(cfg.physics_dt * 1e9))
        self.io_dt_ns = self.physics_dt_ns * self.substeps
        names = tuple(self.m.actuator(i).name for i in range(self.m.nu))
        if names != JOINT_NAMES:
            raise WbmpcError(f"model actuators {names} do not match the joint layout")
        self._qadr = np.array([self.m.jnt_qposadr[self.m.actuator_trnid[i, 0]] for i in range(NJ)])
        self._dadr = np.array([self.m.jnt_dofadr[self.m.actuator_trnid[i, 0]] for i in range(NJ)])
        self.torque_limit = self.m.actuator_forcerange[:, 1].copy()
        self._kp = np.full(NJ, np.nan)
        self._kd = np.full(NJ, np.nan)
        self.set_gains(np.full(NJ, cfg.kp), np.full(NJ, cfg.kd))
        self.d.qpos[:] = qpos0
        if qvel0 is not None:
            self.d.qvel[:] = qvel0
        mujoco.mj_forward(self.m, self.d)
        self.hold_current()
        self.t_ns = 0
        self.ticks = 0                   #: I/O ticks stepped
        self.physics_cpu_s = 0.0         #: the stepping thread's CPU time inside mj_step [s] (cpu_clock)
        self.ticks_new_setpoint = 0      #: ticks stepped with a setpoint received since the last one
        self._new_setpoint = False
        #: setpoint latency histogram: [k] = setpoints applied k ticks after the state they were
        #: computed from (plant time at application - setpoint t_ns), the last bin k >= LATENCY_BINS - 1
        self.latency_ticks = [0] * LATENCY_BINS
        self.pushes: list[ActivePush] = []
        self._wrench_on = False
        self.fell = False
        self._push_bodies = {name: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, name)
                             for name in cfg.push_bodies}
        for name, bid in self._push_bodies.items():
            if bid < 0:
                raise WbmpcError(f"push body {name!r} is not a body of the model")
        #: the true self-collision distances (the model's collision sites), every tick
        self.distances = SiteDistances(self.m)
        self.collision = ViolationMonitor()

    def change_model(self, edit) -> object:
        """Edit the plant's own MuJoCo model before the first tick (model error, e.g.
        ``services/motor_sim/model_error.py``): ``edit(m)`` changes ``m`` in place; the model's derived
        constants are recomputed (``mj_setConst``) and the state and setpoint kept. Returns what
        ``edit`` returns."""
        if self.ticks:
            raise WbmpcError("the plant's model can only be changed before its first tick")
        qpos, qvel, ctrl = self.d.qpos.copy(), self.d.qvel.copy(), self.d.ctrl.copy()
        out = edit(self.m)
        mujoco.mj_setConst(self.m, self.d)
        self.d.qpos[:], self.d.qvel[:], self.d.ctrl[:] = qpos, qvel, ctrl
        mujoco.mj_forward(self.m, self.d)
        return out

    # ------------------------------------------------------------------ setpoints
    def set_gains(self, kp: np.ndarray, kd: np.ndarray) -> None:
        """Per-joint PD gains (18,) [N m/rad], [N m s/rad]."""
        if np.array_equal(kp, self._kp) and np.array_equal(kd, self._kd):
            return
        self._kp = np.array(kp, dtype=float)
        self._kd = np.array(kd, dtype=float)
        self.m.actuator_gainprm[:, 0] = 1.0
        self.m.actuator_biasprm[:, 0] = 0.0
        self.m.actuator_biasprm[:, 1] = -self._kp
        self.m.actuator_biasprm[:, 2] = -self._kd

    def set_setpoint(self, q_des: np.ndarray, qd_des: np.ndarray, tau_ff: np.ndarray,
                     kp: np.ndarray, kd: np.ndarray, t_ns: int | None = None) -> None:
        """Hold this setpoint until the next one: eq. (15) at every physics step.

        ``t_ns``: simulated time of the state the setpoint was computed from (a received
        setpoint); it counts the next tick as one with a new setpoint and adds the latency
        ``self.t_ns - t_ns`` to :attr:`latency_ticks`. None for the plant's own holds."""
        self.set_gains(kp, kd)
        self.d.ctrl[:] = tau_ff + self._kp * q_des + self._kd * qd_des
        if t_ns is not None:
            self._count_new(t_ns)

    def window_ctrl(self, sp) -> np.ndarray:
        """Take the gains of setpoint message ``sp`` and return the ``ctrl`` of each tick it covers
        ((ticks, 18): tau_ff + Kp q_des + Kd qd_des, as :meth:`set_setpoint` computes it), for
        :meth:`set_ctrl` tick by tick."""
        self.set_gains(sp.kp, sp.kd)
        kp, kd, a = self._kp, self._kd, sp.ahead
        rows = np.empty((1 + a.shape[0], NJ))
        rows[0] = sp.tau_ff + kp * sp.q_des + kd * sp.qd_des
        if a.shape[0]:
            rows[1:] = a[:, 2] + kp * a[:, 0] + kd * a[:, 1]
        return rows

    def set_ctrl(self, ctrl: np.ndarray, t_ns: int) -> None:
        """Hold the PD setpoint ``ctrl`` (a row of :meth:`window_ctrl`), computed from the state at
        ``t_ns``: counted as a new setpoint with its latency, as in :meth:`set_setpoint`."""
        self.d.ctrl[:] = ctrl
        self._count_new(t_ns)

    def _count_new(self, t_ns: int) -> None:
        """The next tick steps with a new setpoint, computed from the state at ``t_ns``."""
        self._new_setpoint = True
        k = max(0, (self.t_ns - t_ns) // self.io_dt_ns)
        self.latency_ticks[min(k, LATENCY_BINS - 1)] += 1

    def hold_current(self) -> None:
        """Setpoint = current joint angles, zero velocity and feed-forward (used before any setpoint)."""
        self.set_setpoint(self.q_joints(), np.zeros(NJ), np.zeros(NJ), self._kp, self._kd)

    # ------------------------------------------------------------------ pushes
    @property
    def push_bodies(self) -> tuple[str, ...]:
        return tuple(self._push_bodies)

    def add_push(self, body: str, force: np.ndarray, torque: np.ndarray, t_start_ns: int,
                 duration_s: float) -> ActivePush:
        """Schedule an external wrench on ``body`` from ``t_start_ns`` for ``duration_s``."""
        if body not in self._push_bodies:
            raise WbmpcError(f"unknown push body {body!r}; valid bodies {sorted(self._push_bodies)}")
        p = ActivePush(self._push_bodies[body], np.asarray(force, float), np.asarray(torque, float),
                       t_start_ns, t_start_ns + int(round(duration_s * 1e9)))
        self.pushes.append(p)
        return p

    def _apply_pushes(self) -> None:
        if not self.pushes and not self._wrench_on:
            return
        xf = self.d.xfrc_applied
        xf[:] = 0.0
        self._wrench_on = False
        t = self.t_ns
        for p in self.pushes:
            if p.t_start_ns <= t < p.t_end_ns:
                xf[p.body_id, :3] += p.force
                xf[p.body_id, 3:] += p.torque
                self._wrench_on = True
        self.pushes = [p for p in self.pushes if p.t_end_ns > t]

    # ------------------------------------------------------------------ stepping
    def substep(self) -> None:
        """One physics step (advances ``t_ns`` by physics_dt)."""
        self._apply_pushes()
        mujoco.mj_step(self.m, self.d)
        self.t_ns += self.physics_dt_ns

    def step_tick(self) -> None:
        """One I/O tick: ``substeps`` physics steps, then the fall check.

        Without a push in force or pending, nothing changes inside the tick, so MuJoCo takes the
        ``substeps`` steps in one call (the same steps, without a Python round trip each)."""
        clock = self._cpu_clock
        c0 = clock() if clock is not None else 0.0
        if self.pushes or self._wrench_on:
            for _ in range(self.substeps):
                self.substep()
        else:
            mujoco.mj_step(self.m, self.d, self.substeps)
            self.t_ns += self.io_dt_ns
        if clock is not None:
            self.physics_cpu_s += clock() - c0
        self.ticks += 1
        if self._new_setpoint:
            self.ticks_new_setpoint += 1
            self._new_setpoint = False
        self._check_fall()
        # site positions of the tick's last physics step (mj_step's kinematics, 50 us old)
        self.collision.update(self.distances.values(self.d), self.io_dt_ns * 1e-9)

    def _check_fall(self) -> None:
        if self.fell:
            return
        z, w, x, y, qz = self.d.qpos[2:7].tolist()
        n = w * w + x * x + y * y + qz * qz
        # tilt = angle between the base z axis and the world z axis: R[2, 2] = 1 - 2 (x^2 + y^2) / |q|^2
        c = 1.0 - 2.0 * (x * x + y * y) / n if n > 0 else math.nan
        tilt = math.acos(min(1.0, max(-1.0, c))) if math.isfinite(c) else math.inf
        if (not z >= self.cfg.fall_height or tilt > self.cfg.fall_tilt
                or not np.isfinite(self.d.qpos).all()):
            self.fell = True

    def setpoint_figures(self) -> dict:
        """Diag-ready counters: ticks, ticks with a new setpoint, the latency histogram, the time
        spent in mj_step (``physics_s``: MuJoCo's wall-clock timer; ``physics_cpu_s``: thread CPU)."""
        out = {"ticks": self.ticks, "ticks_new_setpoint": self.ticks_new_setpoint,
               # MuJoCo's own timer of mj_step (seconds of this episode's physics, its clock)
               "physics_s": float(self.d.timer[mujoco.mjtTimer.mjTIMER_STEP].duration),
               # the same steps by the stepping thread's CPU clock, if given one (the wall timer
               # above also counts the time the thread was preempted inside mj_step)
               "physics_cpu_s": self.physics_cpu_s}
        for k, n in enumerate(self.latency_ticks):
            out[f"latency_ticks_{k}"] = n
        return out

    # ------------------------------------------------------------------ state
    def q_joints(self) -> np.ndarray:
        return self.d.qpos[self._qadr]

    def qd_joints(self) -> np.ndarray:
        return self.d.qvel[self._dadr]

    @property
    def qpos(self) -> np.ndarray:
        return self.d.qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        return self.d.qvel.copy()

    def torso_height(self) -> float:
        return float(self.d.qpos[2])
