"""motor_sim node: owns simulated time; publishes state at 1 kHz, applies setpoints and pushes.

realtime: each 1 ms tick is paced to the wall clock with absolute deadlines (overruns counted);
the newest setpoint is held. lockstep: the tick that starts at t is stepped only once the
setpoint for t has arrived (a LockstepTimeout after ``lockstep.timeout_s``).

realtime faults (counted in the diag): setpoints are kept in (t_ns, seq) order, so a duplicate
(``setpoints_duplicate``) or an older one (``setpoints_old``) is dropped while a restarted
interpolator (seq from 0, current t) is accepted; once setpoints have come, a held setpoint older
than ``motor_sim.setpoint_timeout_s`` of simulated time is replaced by the damping fallback (kp = 0,
kd = ``interpolator.fallback_kd``; ``setpoint_timeouts`` events, ``fallback_ticks``) until a new
one arrives. A restarted motor_sim starts again at t = 0 from the nominal stance.
"""
from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from shared.config import StackConfig
from shared.errors import LockstepTimeout, WbmpcError
from shared.ordering import order_key
from shared.messages import Control, Push, Setpoint, State
from shared.robot.layout import NJ
from shared.robot.stance import nominal_qpos
from shared.transport import Node
from services.motor_sim.plant import Plant

log = logging.getLogger(__name__)


class MotorSimNode:
    def __init__(self, cfg: StackConfig, wait_start: bool, setpoint_timeout_s: float = 0.1,
                 remap=()):
        self.cfg = cfg
        self.wait_start = wait_start or cfg.mode == "lockstep"
        self.setpoint_timeout_ns = int(round(setpoint_timeout_s * 1e9))
        self.node = Node(cfg.transport, "motor_sim", remap=remap)
        t = self.node.topics
        self.sp_box = self.node.inbox(t.setpoint, Setpoint.decode)
        self.push_box = self.node.inbox(t.cmd_push, Push.decode)
        self.ctl_box = self.node.inbox(t.control, Control.decode)
        self.plant = Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance))
        self.counts = {"setpoints_used": 0, "setpoints_late": 0, "setpoints_old": 0,
                       "pushes_received": 0, "pushes_rejected": 0, "overruns": 0,
                       "setpoints_duplicate": 0, "setpoint_timeouts": 0, "fallback_ticks": 0}
        self.last_sp: Setpoint | None = None
        self._last_published_t: int | None = None
        self.fallback = False
        self.duration_ns = 0
        self.done = False
        self._wall0 = None
        self._sim0 = 0
        self._next_diag = 0.0

    # ------------------------------------------------------------------ helpers
    def publish_state(self) -> None:
        key = self.node.topics.state
        p = self.plant
        self.node.put(key, State(seq=self.node.next_seq(key), t_ns=p.t_ns, q=p.qpos, v=p.qvel,
                                 fell=p.fell))
        self._last_published_t = p.t_ns

    def take_pushes(self) -> None:
        for msg in self.push_box.drain():
            self.counts["pushes_received"] += 1
            t0 = msg.t_apply_ns if msg.t_apply_ns > 0 else self.plant.t_ns
            try:
                self.plant.add_push(msg.body, msg.force, msg.torque, t0, msg.duration_s)
                log.info("push on %s: F=%s for %.3f s from t=%.3f s", msg.body, msg.force,
                         msg.duration_s, t0 * 1e-9)
            except WbmpcError as e:
                self.counts["pushes_rejected"] += 1
                log.warning("push rejected: %s", e)

    def apply(self, sp: Setpoint) -> None:
        self.plant.set_setpoint(sp.q_des, sp.qd_des, sp.tau_ff, sp.kp, sp.kd)
        if self.fallback:
            self.fallback = False
            log.info("setpoints resumed at t = %.3f s", self.plant.t_ns * 1e-9)
        self.last_sp = sp
        self.counts["setpoints_used"] += 1

    def take_setpoints(self) -> None:
        """realtime: apply the new setpoints in (t_ns, seq) order; the damping fallback when the
        held one is older than the setpoint timeout."""
        for sp in self.sp_box.drain():
            if self.last_sp is not None and order_key(sp) <= order_key(self.last_sp):
                dup = order_key(sp) == order_key(self.last_sp)
                self.counts["setpoints_duplicate" if dup else "setpoints_old"] += 1
                continue
            self.apply(sp)
        if (self.last_sp is None or not self.setpoint_timeout_ns
                or self.plant.t_ns - self.last_sp.t_ns <= self.setpoint_timeout_ns):
            return
        if not self.fallback:
            self.fallback = True
            self.counts["setpoint_timeouts"] += 1
            log.warning("no setpoint since t = %.3f s: damping fallback at t = %.3f s",
                        self.last_sp.t_ns * 1e-9, self.plant.t_ns * 1e-9)
            z = np.zeros(NJ)
            self.plant.set_setpoint(z, z, z, z, np.full(NJ, self.cfg.interpolator.fallback_kd))
        self.counts["fallback_ticks"] += 1

    def diag(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_diag:
            return
        self._next_diag = now + self.cfg.motor_sim.diag_period_s
        wall = (now - self._wall0) if self._wall0 is not None else 0.0
        sim = (self.plant.t_ns - self._sim0) * 1e-9
        bad = self.sp_box.bad + self.push_box.bad + self.ctl_box.bad
        self.node.publish_diag(self.plant.t_ns, {
            **self.counts, "realtime_factor": sim / wall if wall > 0 else 0.0,
            "sim_time_s": self.plant.t_ns * 1e-9, "fell": self.plant.fell,
            "torso_height_m": self.plant.torso_height(), "bad_dropped": bad,
            "done": self.done, "started": self._wall0 is not None, "mode": self.cfg.mode,
            "fallback": self.fallback})

    # ------------------------------------------------------------------ run
    def wait_for_start(self, stop: threading.Event) -> bool:
        while not stop.is_set():
            msg = self.ctl_box.get(timeout=0.1)
            self.diag()
            if msg is not None and msg.action == "start":
                self.duration_ns = int(round(msg.duration_s * 1e9))
                return True
        return False

    def wait_for_first_plan(self, stop: threading.Event, timeout: float) -> bool:
        """realtime: hold the initial state until the planner has published a plan (solved from it),
        so that the clock does not start in the damping fallback while the planner builds its
        first plan. The state is re-published every second meanwhile (for late subscribers); after
        ``timeout`` seconds the clock starts anyway (logged)."""
        plans = self.node.inbox(self.node.topics.plan, lambda b: b, maxlen=4)
        deadline = time.monotonic() + timeout
        while not stop.is_set():
            self.publish_state()
            if plans.get(timeout=1.0) is not None:
                return True
            self.diag()
            if time.monotonic() > deadline:
                log.warning("no plan within %.1f s: starting the clock without one", timeout)
                return True
        return False

    def run(self, stop: threading.Event) -> int:
        self.node.announce()
        log.info("motor_sim up (%s), %d physics steps per tick", self.cfg.mode, self.plant.substeps)
        if self.wait_start and not self.wait_for_start(stop):
            return 0
        lockstep = self.cfg.mode == "lockstep"
        timeout = self.cfg.lockstep.timeout_s
        period = self.plant.io_dt_ns * 1e-9
        if not lockstep and not self.wait_for_first_plan(stop, timeout):
            return 0
        self._wall0 = time.monotonic()
        self._sim0 = self.plant.t_ns
        deadline = time.monotonic()
        while not stop.is_set():
            if self._last_published_t != self.plant.t_ns:     # the start handshake sent t = 0
                self.publish_state()
            if self.duration_ns and self.plant.t_ns >= self.duration_ns:
                break
            t = self.plant.t_ns
            if lockstep:
                sp = self.sp_box.wait_for(lambda s: s.t_ns >= t, timeout)
                if sp is None:
                    raise LockstepTimeout(
                        f"motor_sim: no setpoint for t = {t * 1e-9:.3f} s within {timeout} s "
                        f"(is the interpolator running?)")
                if sp.t_ns != t:
                    raise LockstepTimeout(f"motor_sim: setpoint for t = {sp.t_ns} ns arrived "
                                          f"while waiting for t = {t} ns")
                self.apply(sp)
            else:
                self.take_setpoints()
            for msg in self.ctl_box.drain():
                if msg.action == "stop":
                    stop.set()
            self.take_pushes()
            self.plant.step_tick()
            self.diag()
            if not lockstep:
                deadline += period
                delay = deadline - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    self.counts["overruns"] += 1
                    if delay < -0.1:       # far behind: do not try to catch up in a burst
                        deadline = time.monotonic()
        self.done = True
        log.info("motor_sim stopped at t = %.3f s (fell: %s): %s", self.plant.t_ns * 1e-9,
                 self.plant.fell, self.counts)
        while not stop.is_set():       # keep answering with final figures until stopped
            self.diag()
            stop.wait(0.05)
        self.diag(force=True)
        return 0

    def close(self) -> None:
        self.node.close()


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    n = MotorSimNode(cfg, wait_start=args.wait_start,
                     setpoint_timeout_s=cfg.motor_sim.setpoint_timeout_s,
                     remap=getattr(args, "remap", ()))
    try:
        return n.run(stop)
    finally:
        n.close()


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--wait-start", action="store_true",
                    help="wait for a 'start' control message before stepping (always so in lockstep)")
    ap.add_argument("--remap", action="append", default=[], metavar="NAME=KEY",
                    help="subscribe to KEY instead of the stack key NAME (setpoint, cmd/push, "
                         "control), e.g. setpoint=faults/humanoid/setpoint behind a fault shim")
