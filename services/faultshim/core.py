"""The fault shim's relay (pure): what comes in, which copies go out when, and its counters.

Incoming payloads go through :class:`shared.faults.FaultInjector`; the copies it makes wait in a
heap ordered by release time (then arrival order) until :meth:`FaultRelay.due` hands them out.
Times are monotonic seconds given by the caller; nothing here reads a clock or touches Zenoh.
"""
from __future__ import annotations

import heapq

from shared.faults import FaultInjector
from shared.messages import crc_attachment


class FaultRelay:
    def __init__(self, injector: FaultInjector):
        self.injector = injector
        self._heap: list = []                 # (release time, order, payload, attachment)
        self._order = 0
        self.corrupted_sent = 0               # published copies whose CRC attachment does not match

    def _push(self, copies) -> None:
        for t_rel, data, att in copies:
            heapq.heappush(self._heap, (t_rel, self._order, data, att))
            self._order += 1

    def feed(self, data: bytes, attachment: bytes | None, now: float) -> None:
        """One incoming payload (with the sender's attachment) received at ``now``."""
        self._push(self.injector.feed(data, now, attachment))

    def due(self, now: float) -> list[tuple[bytes, bytes | None]]:
        """The copies to publish at ``now``, in order (counted as sent)."""
        self._push(self.injector.expired(now))
        out = []
        while self._heap and self._heap[0][0] <= now:
            _, _, data, att = heapq.heappop(self._heap)
            if att is not None and att != crc_attachment(data):
                self.corrupted_sent += 1
            out.append((data, att))
        return out

    def wait_s(self, now: float, longest: float = 0.01) -> float:
        """How long the sender may sleep before the next copy is due (at most ``longest``)."""
        return min(self._heap[0][0] - now if self._heap else longest, longest)

    def figures(self) -> dict:
        c = dict(self.injector.counts)
        c["corrupted"] = c["truncated"] + c["flipped"]
        c["corrupted_sent"] = self.corrupted_sent
        c["queued"] = len(self._heap)
        return c
