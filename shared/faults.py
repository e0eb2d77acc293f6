"""Message fault injection for the fault shim (pure).

Injection (:class:`FaultInjector`, driven by ``python -m services.faultshim``): the first ``skip``
messages pass untouched; then, per incoming message, in this order:

1. dropped with probability ``drop`` (nothing is sent);
2. duplicated with probability ``duplicate`` (two identical copies follow each other);
3. each copy is truncated to a random shorter length with probability ``truncate``, or else
   has one random bit flipped with probability ``flip``;
4. each copy is released ``delay`` seconds after it came in (the order is kept);
5. with probability ``reorder`` a copy is held back and released right after the next message's
   copies (the two swap), or ``hold_s`` after its release time if no message follows.

Every draw comes from one ``random.Random(seed)`` in a fixed order, so the same input sequence
gets the same faults.

The receivers' guards against these faults (``order_key``, ``ClockWatch``) are in
shared/ordering.py.
"""
from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass(frozen=True)
class FaultSpec:
    drop: float = 0.0         #: probability that a message is dropped
    delay: float = 0.0        #: added latency of every message [s]
    duplicate: float = 0.0    #: probability that a message is sent twice
    reorder: float = 0.0      #: probability that a copy swaps with the next message
    truncate: float = 0.0     #: probability that a copy is cut short
    flip: float = 0.0         #: probability that a copy has one bit flipped
    hold_s: float = 0.02      #: longest hold of a reordered copy when nothing follows [s]
    skip: int = 0             #: the first ``skip`` messages pass untouched (faults start after)

    def __post_init__(self):
        for name in ("drop", "duplicate", "reorder", "truncate", "flip"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"--{name} {p}: a probability must be in [0, 1]")
        if not self.delay >= 0.0 or not self.hold_s >= 0.0 or self.skip < 0:
            raise ValueError("delay, hold_s and skip must be non-negative")


class FaultInjector:
    """Turns each incoming message into the copies to send and their release times."""

    def __init__(self, spec: FaultSpec, seed: int = 0):
        self.spec = spec
        self.rng = random.Random(seed)
        self.counts = {"received": 0, "sent": 0, "dropped": 0, "duplicated": 0, "truncated": 0,
                       "flipped": 0, "reordered": 0}
        self._held: tuple[float, bytes, object] | None = None

    def _corrupt(self, data: bytes) -> bytes:
        s, rng = self.spec, self.rng
        r_trunc, r_flip, r_pos = rng.random(), rng.random(), rng.random()
        if not data:
            return data
        if r_trunc < s.truncate:
            self.counts["truncated"] += 1
            return data[:int(r_pos * len(data))]          # 0 .. len - 1 bytes
        if r_flip < s.flip:
            self.counts["flipped"] += 1
            bit = int(r_pos * len(data) * 8)
            b = bytearray(data)
            b[bit // 8] ^= 1 << (bit % 8)
            return bytes(b)
        return data

    def feed(self, data: bytes, now: float, meta: object = None) -> list[tuple[float, bytes, object]]:
        """Copies of ``data`` (received at ``now``, monotonic seconds) as (release time, bytes,
        ``meta``) in send order; a copy held back by an earlier call comes out after them, with
        its own ``meta`` (e.g. the sample's attachment)."""
        s, rng, c = self.spec, self.rng, self.counts
        c["received"] += 1
        if c["received"] <= s.skip:
            c["sent"] += 1
            return [(now, data, meta)]
        r_drop, r_dup = rng.random(), rng.random()
        out: list[tuple[float, bytes, object]] = []
        if r_drop < s.drop:
            c["dropped"] += 1
        else:
            n = 2 if r_dup < s.duplicate else 1
            c["duplicated"] += n - 1
            for _ in range(n):
                out.append((now + s.delay, self._corrupt(data), meta))
        if self._held is not None:                 # the held copy goes after this message
            t_rel = max(self._held[0], out[-1][0] if out else now + s.delay)
            out.append((t_rel, self._held[1], self._held[2]))
            self._held = None
        elif out and rng.random() < s.reorder:
            c["reordered"] += 1
            self._held = out.pop()
        c["sent"] += len(out)
        return out

    def expired(self, now: float) -> list[tuple[float, bytes, object]]:
        """The held copy, if it has waited ``hold_s`` past its release time with nothing after it."""
        if self._held is not None and now >= self._held[0] + self.spec.hold_s:
            out, self._held = [self._held], None
            self.counts["sent"] += 1
            return out
        return []
