"""Commander: validated velocity commands and pushes from a CLI, a Python API or scenario files.

``Commander`` (which needs Zenoh) is imported lazily, so ``services.commander.profiles``
(validation and scenario files) stays importable without opening or importing the transport.
"""
from __future__ import annotations

from typing import Any

from services.commander.profiles import Scenario, load_scenario, make_push, make_velocity

__all__ = ["Commander", "make_velocity", "make_push", "load_scenario", "Scenario"]


def __getattr__(name: str) -> Any:
    if name == "Commander":
        from services.commander.api import Commander
        return Commander
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
