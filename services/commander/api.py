"""Python API of the commander, for scripts::

    from services.commander import Commander

    with Commander() as cmd:
        cmd.velocity(0.3)                          # walk forward at 0.3 m/s
        cmd.push("base", (0.0, 40.0, 0.0), duration=0.1)
        cmd.profile([(0.0, 0.0, 0.0, 0.0), (2.0, 0.3, 0.0, 0.0), (4.0, 0.0, 0.0, 0.0)])

Every command is validated first (:mod:`services.commander.profiles`: out-of-range input is
rejected with :class:`CommandError`, never clamped) and is sent only once a subscriber
(planner for velocities, motor_sim for pushes) is matched on its key.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Sequence

from shared.config import StackConfig, load_stack_config
from shared.errors import CommandError
from shared.livestack import NoStack, live_config, why_unmatched
from shared.messages import Message, Push, VelocityCommand
from shared.ticker import Ticker
from shared.transport import Node

from services.commander.profiles import make_push, make_velocity

_SERVICE_OF = {"cmd/velocity": "the planner", "cmd/push": "motor_sim"}


def load_config(config_path: str | Path | None = None, base_port: int | None = None) -> StackConfig:
    """The stack configuration with an optional ``transport.base_port`` override."""
    cfg = load_stack_config(config_path)
    if base_port is not None:
        cfg = dataclasses.replace(cfg, transport=dataclasses.replace(cfg.transport,
                                                                     base_port=int(base_port)))
    return cfg


def resolve_config(config_path: str | Path | None = None, base_port: int | None = None
                   ) -> tuple[StackConfig, bool]:
    """(configuration, found): with neither ``config_path`` nor ``base_port``, the live stack's
    (runs/current/stack.json: its ports, namespace, ACL credentials) if one runs, else the
    default configuration; otherwise the given file and port."""
    if config_path is None and base_port is None:
        try:
            return live_config(), True
        except NoStack:
            pass
    return load_config(config_path, base_port), False


def t_apply_ns_of(t_apply_s: Any) -> int:
    """Simulated apply time [s] -> [ns]; rejects negative or non-finite values."""
    if isinstance(t_apply_s, bool) or not isinstance(t_apply_s, (int, float)) \
            or not math.isfinite(t_apply_s) or t_apply_s < 0:
        raise CommandError(f"t_apply_s = {t_apply_s!r}: must be a finite number >= 0 "
                           f"(simulated time [s]; 0 = on receipt)")
    return round(float(t_apply_s) * 1e9)


class Commander:
    """A tool Zenoh session that sends validated velocity commands and pushes.

    With no ``config_path`` and no ``base_port`` it talks to the live stack started by
    ``wbmpc up`` (its settings from runs/current/stack.json), else to the default config."""

    def __init__(self, config_path: str | Path | None = None, base_port: int | None = None,
                 connect_timeout: float = 5.0):
        self.cfg, self.live = resolve_config(config_path, base_port)
        self.limits = self.cfg.commands
        self.bodies: tuple[str, ...] = tuple(self.cfg.motor_sim.push_bodies)
        self.connect_timeout = float(connect_timeout)
        self.node = Node(self.cfg.transport, "commander")   # listens nowhere; its ACL identity
        self.topics = self.node.topics

    # -- sending
    def _send(self, key: str, msg: Message) -> None:
        if not self.node.wait_matching(key, self.connect_timeout):
            self._unmatched(key)
        self.node.put(key, msg)

    def _unmatched(self, key: str) -> None:
        what = next((v for k, v in _SERVICE_OF.items() if key.endswith(k)), "its service")
        peers = len(list(self.node.session.info.peers_zid()))
        raise CommandError(why_unmatched(self.cfg, key, what, peers))

    def velocity(self, vx: float, vy: float = 0.0, wz: float = 0.0, height: float | None = None,
                 t_apply_s: float = 0.0) -> VelocityCommand:
        """Validate and publish a velocity command on cmd/velocity; returns what was sent."""
        key = self.topics.cmd_velocity
        make_velocity(self.limits, vx, vy, wz, height)          # validate before taking a seq
        msg = make_velocity(self.limits, vx, vy, wz, height, t_apply_ns=t_apply_ns_of(t_apply_s),
                            seq=self.node.next_seq(key), t_ns=time.time_ns())
        self._send(key, msg)
        return msg

    def push(self, body: str, force: Sequence[float], torque: Sequence[float] = (0.0, 0.0, 0.0),
             duration: float = 0.1, t_apply_s: float = 0.0) -> Push:
        """Validate and publish a push on cmd/push (motor_sim); returns what was sent."""
        key = self.topics.cmd_push
        t_apply_ns = t_apply_ns_of(t_apply_s)
        make_push(self.limits, self.bodies, body, force, torque, duration)
        msg = make_push(self.limits, self.bodies, body, force, torque, duration,
                        t_apply_ns=t_apply_ns, seq=self.node.next_seq(key), t_ns=time.time_ns())
        self._send(key, msg)
        return msg

    def profile(self, points: Sequence[tuple[float, float, float, float]], period: float = 0.05,
                height: float | None = None) -> list[VelocityCommand]:
        """Publish a velocity profile in real time; returns the commands sent.

        ``points`` are ``(t_s, vx, vy, wz)`` waypoints, ``t_s`` >= 0 and non-decreasing (a repeated
        time is a step). The velocity is interpolated linearly and published every ``period``
        seconds at absolute deadlines ``start + k * period`` (no drift), plus one command at the
        last waypoint's time. Every point is validated before anything is sent. Each command
        applies on receipt (``t_apply_ns = 0``).
        """
        if isinstance(period, bool) or not isinstance(period, (int, float)) \
                or not math.isfinite(period) or period <= 0:
            raise CommandError(f"period = {period!r}: must be a finite number > 0 [s]")
        pts: list[tuple[float, float, float, float]] = []
        for i, p in enumerate(points):
            try:
                t, vx, vy, wz = p
            except (TypeError, ValueError):
                raise CommandError(f"points[{i}] = {p!r}: expected (t_s, vx, vy, wz)") from None
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
                raise CommandError(f"points[{i}].t_s = {t!r}: must be a finite number >= 0")
            if pts and t < pts[-1][0]:
                raise CommandError(f"points[{i}].t_s = {t!r}: before the previous point "
                                   f"({pts[-1][0]}); times must be non-decreasing")
            try:
                c = make_velocity(self.limits, vx, vy, wz, height)
            except CommandError as e:
                raise CommandError(f"points[{i}]: {e}") from None
            pts.append((float(t), c.vx, c.vy, c.wz))
        if not pts:
            return []
        key = self.topics.cmd_velocity
        if not self.node.wait_matching(key, self.connect_timeout):
            self._unmatched(key)
        t_end = pts[-1][0]
        times = [k * period for k in range(int(math.floor(t_end / period + 1e-9)) + 1)]
        if t_end - times[-1] > 1e-9:
            times.append(t_end)
        sent = []
        ticker = Ticker(period, rebase_after_s=None)     # every point is sent; a late one at once
        for i, t in enumerate(times):
            if i:                                         # times[0] = 0: at the start
                ticker.wait(at=t)
            vx, vy, wz = _interpolate(pts, t)
            sent.append(self.velocity(vx, vy, wz, height))
        return sent

    # -- lifetime
    def close(self) -> None:
        self.node.close()

    def __enter__(self) -> "Commander":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _interpolate(pts: list[tuple[float, float, float, float]], t: float) -> tuple[float, float, float]:
    """Linear interpolation of (vx, vy, wz) at ``t``; at a repeated time the later point wins."""
    if t <= pts[0][0]:
        return pts[0][1:]
    for (t0, *a), (t1, *b) in zip(pts, pts[1:]):
        if t0 <= t < t1:
            s = (t - t0) / (t1 - t0)
            # min/max only guard against rounding: the result lies between two valid points
            return tuple(min(max(x + s * (y - x), min(x, y)), max(x, y))  # type: ignore[return-value]
                         for x, y in zip(a, b))
    return pts[-1][1:]
