"""Notes: what a pure step has to say (a clock reset, a fallback), for its shell to log.

A step never logs; it appends ``(level, text)`` to its :class:`Notes` (levels are the ``logging``
module's numbers) and the shell hands them to its logger after every step.
"""
from __future__ import annotations

import logging


class Notes:
    def __init__(self):
        self._items: list[tuple[int, str]] = []

    def info(self, text: str) -> None:
        self._items.append((logging.INFO, text))

    def warning(self, text: str) -> None:
        self._items.append((logging.WARNING, text))

    def extend(self, items) -> None:
        """Take ``(level, text)`` items (another step's drained notes) as this one's."""
        self._items.extend(items)

    def drain(self) -> list[tuple[int, str]]:
        """The notes since the last drain, oldest first."""
        out, self._items = self._items, []
        return out

    def log_to(self, logger: logging.Logger) -> None:
        """Drain the notes into ``logger`` (shells only)."""
        for level, text in self.drain():
            logger.log(level, text)
