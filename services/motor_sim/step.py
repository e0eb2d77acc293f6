"""The motor_sim step: all of motor_sim's policy around the plant, on decoded messages (pure).

motor_sim owns simulated time: each tick publishes the state at t (:meth:`MotorSimStep.state`),
takes the setpoints and pushes that arrived, and steps the plant by one I/O tick (``io_dt``).
The mode is an explicit input (``lockstep``):

- lockstep: the tick at t is stepped with exactly the setpoint for t (the shell waits for it; a
  setpoint for another time is a LockstepTimeout).
- realtime: setpoints are kept in (t_ns, seq) order, so a duplicate (``setpoints_duplicate``) or
  an older one (``setpoints_old``) is dropped while a restarted interpolator (seq from 0, current
  t) is accepted; the newest is held. Once setpoints have come, a held setpoint older than
  ``motor_sim.setpoint_timeout_s`` of simulated time is replaced by the damping fallback
  (kp = 0, kd = ``interpolator.fallback_kd``; ``setpoint_timeouts`` events, ``fallback_ticks``)
  until a new one arrives.

A push applies from its ``t_apply_ns`` (0: from the tick it is taken at); a push on an unknown
body is rejected and counted (``pushes_rejected``). A new step starts at t = 0 from the nominal
stance (a restarted motor_sim).

A fall is noted once, when it happens (``fell_at_s``, the torso height then). :meth:`reset`
(``wbmpc reset``) starts a new episode in the same process: the plant back at the nominal stance
at the origin and the clock at t = 0 again, exactly as a restarted motor_sim (the planner and the
interpolator reset on the clock going back); held setpoints and pending pushes are dropped, and
a realtime setpoint from after the current time (the old clock's) is dropped (``setpoints_future``).
Counters are of the run; ``episode``, ``falls`` and ``run_sim_time_s`` tell the episodes apart.
"""
from __future__ import annotations

from typing import Callable, Iterable, Sequence

import numpy as np

from shared.config import StackConfig
from shared.errors import LockstepTimeout, WbmpcError
from shared.messages import Push, Setpoint, State
from shared.notes import Notes
from shared.ordering import order_key
from shared.robot.conventions import heading_velocity
from shared.robot.layout import NJ
from shared.robot.stance import nominal_qpos
from services.motor_sim.plant import Plant


class MotorSimStep:
    """Setpoints and pushes in, the plant stepped and its state out; counters for the diag."""

    def __init__(self, cfg: StackConfig, lockstep: bool | None = None,
                 cpu_clock: Callable[[], float] | None = None):
        """``cpu_clock``: handed to the plant (``Plant``: the CPU time of its physics)."""
        self.cfg = cfg
        self.lockstep = cfg.mode == "lockstep" if lockstep is None else bool(lockstep)
        self._cpu_clock = cpu_clock
        self.plant = Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance), cpu_clock=cpu_clock)
        self.setpoint_timeout_ns = int(round(cfg.motor_sim.setpoint_timeout_s * 1e9))
        self._fallback_kd = np.full(NJ, cfg.interpolator.fallback_kd)
        self.counts = {"setpoints_used": 0, "setpoints_late": 0, "setpoints_old": 0,
                       "pushes_received": 0, "pushes_rejected": 0, "setpoints_duplicate": 0,
                       "setpoint_timeouts": 0, "fallback_ticks": 0, "setpoints_future": 0}
        self.notes = Notes()
        self.last_sp: Setpoint | None = None   #: the setpoint held
        self._ctrl = np.zeros((0, NJ))         # realtime: the plant ctrl of each tick last_sp covers
        self.fallback = False                  #: damping after a setpoint timeout
        self.end_ns = 0                        #: the run ends at this simulated time (0: never)
        self.seq = 0                           #: seq of the next state
        self.state_t: int | None = None        #: time of the last state made
        self.episode = 1                       #: episodes of this process (a reset starts the next)
        self.falls = 0                         #: falls over the run
        self.fell_at_ns: int | None = None     #: when the plant fell in this episode
        self._past_ns = 0                      # simulated time of the episodes before this one

    @property
    def t_ns(self) -> int:
        return self.plant.t_ns

    @property
    def period_s(self) -> float:
        """One I/O tick [s]."""
        return self.plant.io_dt_ns * 1e-9

    @property
    def finished(self) -> bool:
        return bool(self.end_ns) and self.plant.t_ns >= self.end_ns

    def state(self) -> State:
        """The state message of the current time."""
        p = self.plant
        st = State(seq=self.seq, t_ns=p.t_ns, q=p.qpos, v=p.qvel, fell=p.fell)
        self.seq += 1
        self.state_t = p.t_ns
        return st

    def tick(self, setpoints: Sequence[Setpoint], pushes: Iterable[Push] = ()) -> None:
        """Take what arrived since the last tick and step the plant by one I/O tick (lockstep:
        ``setpoints`` is the one for the current time)."""
        if self.lockstep:
            self._lockstep_setpoint(setpoints)
        else:
            self._take_setpoints(setpoints)
        for msg in pushes:
            self._push(msg)
        self.plant.step_tick()
        if self.plant.fell and self.fell_at_ns is None:
            self.fell_at_ns = self.plant.t_ns
            self.falls += 1
            self.notes.warning(f"fell at t = {self.plant.t_ns * 1e-9:.3f} s (episode {self.episode}): "
                               f"torso height {self.plant.torso_height():.3f} m")

    def reset(self) -> None:
        """A new episode: the nominal stance at the origin, the clock at t = 0 (module doc)."""
        t_old, fell = self.plant.t_ns, self.plant.fell
        self._past_ns += t_old
        self.plant = Plant(self.cfg.motor_sim, nominal_qpos(self.cfg.planner.stance), cpu_clock=self._cpu_clock)
        self.last_sp, self.fallback, self.fell_at_ns, self.state_t = None, False, None, None
        self._ctrl = np.zeros((0, NJ))
        self.episode += 1
        self.notes.warning(f"reset at t = {t_old * 1e-9:.3f} s (fell: {fell}): episode {self.episode} "
                           f"starts at t = 0 from the nominal stance at the origin")

    # ------------------------------------------------------------------ setpoints
    def _apply(self, sp: Setpoint) -> None:
        self.plant.set_setpoint(sp.q_des, sp.qd_des, sp.tau_ff, sp.kp, sp.kd, t_ns=sp.t_ns)
        if self.fallback:
            self.fallback = False
            self.notes.info(f"setpoints resumed at t = {self.plant.t_ns * 1e-9:.3f} s")

    def _ctrl_tick(self, sp: Setpoint, j: int) -> None:
        self.plant.set_ctrl(self._ctrl[j], sp.t_ns)
        if self.fallback:
            self.fallback = False
            self.notes.info(f"setpoints resumed at t = {self.plant.t_ns * 1e-9:.3f} s")

    def _lockstep_setpoint(self, setpoints: Sequence[Setpoint]) -> None:
        t = self.plant.t_ns
        if not setpoints:
            raise LockstepTimeout(f"motor_sim: no setpoint for t = {t * 1e-9:.3f} s")
        for sp in setpoints:
            if sp.t_ns != t:
                raise LockstepTimeout(f"motor_sim: setpoint for t = {sp.t_ns} ns arrived "
                                      f"while waiting for t = {t} ns")
            self._apply(sp)
            self.last_sp = sp
            self.counts["setpoints_used"] += 1

    def _take_setpoints(self, setpoints: Sequence[Setpoint]) -> None:
        """realtime: keep the newest setpoint message; step this tick with its setpoint for this
        tick (a window's, see Setpoint.ahead), or with a newly arrived one's last, else hold."""
        t = self.plant.t_ns
        new = False
        for sp in setpoints:
            if sp.t_ns > t:                        # for a state not yet made: the old clock's
                self.counts["setpoints_future"] += 1
                continue
            if self.last_sp is not None and order_key(sp) <= order_key(self.last_sp):
                dup = order_key(sp) == order_key(self.last_sp)
                self.counts["setpoints_duplicate" if dup else "setpoints_old"] += 1
                continue
            self.last_sp, new = sp, True
            self.counts["setpoints_used"] += 1
        sp = self.last_sp
        if new:
            self._ctrl = self.plant.window_ctrl(sp)
        if sp is not None:
            j = sp.index(t)
            if j is not None:
                self._ctrl_tick(sp, j)
            elif new:                              # late: newer than what is held all the same
                self._ctrl_tick(sp, len(self._ctrl) - 1)
        if (sp is None or not self.setpoint_timeout_ns
                or t - sp.end_ns <= self.setpoint_timeout_ns):
            return
        if not self.fallback:          # the held setpoint timed out: damping until a new one
            self.fallback = True
            self.counts["setpoint_timeouts"] += 1
            self.notes.warning(f"no setpoint since t = {self.last_sp.t_ns * 1e-9:.3f} s: damping "
                               f"fallback at t = {self.plant.t_ns * 1e-9:.3f} s")
            z = np.zeros(NJ)
            self.plant.set_setpoint(z, z, z, z, self._fallback_kd)
        self.counts["fallback_ticks"] += 1

    # ------------------------------------------------------------------ pushes
    def _push(self, msg: Push) -> None:
        self.counts["pushes_received"] += 1
        t0 = msg.t_apply_ns if msg.t_apply_ns > 0 else self.plant.t_ns
        try:
            self.plant.add_push(msg.body, msg.force, msg.torque, t0, msg.duration_s)
            self.notes.info(f"push on {msg.body}: F={msg.force} for {msg.duration_s:.3f} s "
                            f"from t={t0 * 1e-9:.3f} s")
        except WbmpcError as e:
            self.counts["pushes_rejected"] += 1
            self.notes.warning(f"push rejected: {e}")

    def figures(self) -> dict:
        """The step's counters and the plant's figures for the diag."""
        vx, vy, wz = heading_velocity(self.plant.d.qpos, self.plant.d.qvel)
        return {**self.counts, "sim_time_s": self.plant.t_ns * 1e-9, "fell": self.plant.fell,
                "fell_at_s": -1.0 if self.fell_at_ns is None else self.fell_at_ns * 1e-9,
                "torso_height_m": self.plant.torso_height(), "mode": self.cfg.mode,
                "fallback": self.fallback, **self.plant.setpoint_figures(),
                "base_vx": vx, "base_vy": vy, "base_wz": wz, "episode": self.episode, "falls": self.falls,
                "run_sim_time_s": (self._past_ns + self.plant.t_ns) * 1e-9, **self.plant.collision.figures()}
