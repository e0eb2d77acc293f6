"""Every Zenoh key of the stack, in one place.

Keys are ``<ns>/<robot>/<name>``; ``ns`` defaults to ``wbmpc`` and ``robot`` to ``humanoid``.
"""
from __future__ import annotations

from dataclasses import dataclass

SERVICES = ("planner", "interpolator", "motor_sim", "recorder", "commander")
STREAMS = ("state", "plan", "setpoint", "cmd/velocity", "cmd/push", "control")  #: data keys by their name


@dataclass(frozen=True)
class Topics:
    ns: str = "wbmpc"
    robot: str = "humanoid"

    def _k(self, name: str) -> str:
        return f"{self.ns}/{self.robot}/{name}"

    @property
    def state(self) -> str:
        return self._k("state")

    @property
    def plan(self) -> str:
        return self._k("plan")

    @property
    def setpoint(self) -> str:
        return self._k("setpoint")

    @property
    def cmd_velocity(self) -> str:
        return self._k("cmd/velocity")

    @property
    def cmd_push(self) -> str:
        return self._k("cmd/push")

    @property
    def control(self) -> str:
        """Run control (start/stop of a lockstep or scripted run), published by the run orchestrator."""
        return self._k("control")

    def diag(self, service: str) -> str:
        return self._k(f"diag/{service}")

    @property
    def diag_all(self) -> str:
        return self._k("diag/*")

    def alive(self, service: str) -> str:
        return self._k(f"alive/{service}")

    @property
    def alive_all(self) -> str:
        return self._k("alive/*")

    @property
    def everything(self) -> str:
        return self._k("**")

    def key(self, name_or_key: str) -> str:
        """The key of stream ``name_or_key`` (one of ``STREAMS``, e.g. ``plan``); any other value is
        already a full key (e.g. ``faults/humanoid/plan``) and is returned unchanged."""
        return self._k(name_or_key) if name_or_key in STREAMS else name_or_key
