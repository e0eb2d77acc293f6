"""What the recorder keeps, decided before anything is decoded (pure: no Zenoh, Rerun or clock).

:class:`Decimator` keeps one message in N per key, by a counter and the key alone, so the
subscriber callback can drop a message for the price of a dict look-up; only the kept ones are
queued and decoded. :class:`SegmentPolicy` says when a recording file is long or large enough to
start the next segment and which old segments to delete so that the total stays under its cap.
"""
from __future__ import annotations

import dataclasses

from shared.config import RecordLevel, RecorderConfig
from shared.topics import Topics

#: message kinds as the recorder counts them (its diag has received_/kept_/logged_<kind>)
KINDS = ("state", "setpoint", "plan", "cmd_velocity", "cmd_push", "control", "diag", "other")


def level_of(cfg: RecorderConfig) -> RecordLevel | None:
    """The decimation of ``cfg.level`` (None for ``off``: nothing is recorded)."""
    return None if cfg.level == "off" else getattr(cfg, cfg.level)


class KeyKinds:
    """Zenoh key -> message kind (``state``, ``plan``, ..., ``diag``; ``other`` for anything else)."""

    def __init__(self, topics: Topics):
        self._exact = {topics.state: "state", topics.setpoint: "setpoint", topics.plan: "plan",
                       topics.cmd_velocity: "cmd_velocity", topics.cmd_push: "cmd_push",
                       topics.control: "control"}
        self._diag = topics.diag("")
        self._cache: dict[str, str] = {}

    def __call__(self, key: str) -> str:
        kind = self._cache.get(key)
        if kind is None:
            kind = self._exact.get(key) or ("diag" if key.startswith(self._diag) else "other")
            if len(self._cache) < 4096:          # bounded: a stream of odd keys cannot grow it
                self._cache[key] = kind
        return kind


class Decimator:
    """Keeps the first of every ``every`` messages of each key (per key, so each service's diag
    is decimated on its own); commands, control and unknown keys are always kept.

    Not thread-safe by itself: :class:`services.recorder.core.MessageQueue` calls it under its lock.
    """

    def __init__(self, level: RecordLevel, topics: Topics = Topics(), state_every_ticks: int = 1):
        self.kind_of = KeyKinds(topics)
        # state_every counts plant ticks: with a state every few ticks (realtime windows), fewer states
        state_every = max(1, round(level.state_every / max(1, state_every_ticks)))
        self._every = {"state": state_every, "setpoint": level.setpoint_every,
                       "plan": level.plan_every, "diag": level.diag_every}
        self._count: dict[str, int] = {}
        self.offered = dict.fromkeys(KINDS, 0)    #: messages offered, per kind
        self.kept = dict.fromkeys(KINDS, 0)       #: messages kept (to be decoded), per kind

    def every(self, kind: str) -> int:
        """One message of ``kind`` kept in this many."""
        return self._every.get(kind, 1)

    def keep(self, key: str) -> str | None:
        """The message's kind if the message on ``key`` is to be kept, else None."""
        kind = self.kind_of(key)
        self.offered[kind] += 1
        every = self._every.get(kind, 1)
        n = self._count.get(key, 0)
        if len(self._count) < 4096 or key in self._count:
            self._count[key] = n + 1
        if n % every:
            return None
        self.kept[kind] += 1
        return kind


@dataclasses.dataclass(frozen=True)
class SegmentPolicy:
    """When to start a new segment and which old ones to delete.

    ``segment_ns``: the longest stretch of simulated time in one segment (0: no limit);
    ``segment_bytes``: the largest segment (0: no limit); ``keep_bytes``: the cap on the total
    size of the segments kept, the current one included (0: keep everything).
    """
    segment_ns: int = 0
    segment_bytes: int = 0
    keep_bytes: int = 0

    @classmethod
    def from_config(cls, cfg: RecorderConfig) -> "SegmentPolicy":
        return cls(segment_ns=int(round(cfg.segment_s * 1e9)), segment_bytes=int(cfg.segment_mb * 1e6),
                   keep_bytes=int(cfg.keep_mb * 1e6))

    def rotate(self, t0_ns: int | None, t_ns: int, size_bytes: int) -> bool:
        """True if the segment that started at simulated time ``t0_ns`` (None: no data yet), is
        now at ``t_ns`` and holds ``size_bytes``, should be closed and a new one started."""
        if t0_ns is None:
            return False
        if self.segment_ns and t_ns - t0_ns >= self.segment_ns:
            return True
        if t_ns < t0_ns:                  # the stack's clock restarted: keep the segment
            return False
        return bool(self.segment_bytes and size_bytes >= self.segment_bytes)

    def to_delete(self, sizes: list[int]) -> int:
        """How many of the oldest closed segments to delete; ``sizes`` are every segment's size,
        oldest first, the last one being the segment being written (never deleted)."""
        if not self.keep_bytes:
            return 0
        total = sum(sizes)
        n = 0
        while n < len(sizes) - 1 and total > self.keep_bytes:
            total -= sizes[n]
            n += 1
        return n
