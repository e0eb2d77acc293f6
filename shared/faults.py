"""Message faults: injection (the fault shim) and the receivers' guards against them (pure).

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

Guards used by the node shells:

- :class:`ClockWatch` sorts the simulated times of a stream into new, old (duplicate or out of
  order) and reset (the publisher's clock restarted, e.g. a restarted motor_sim starts at t = 0).
- :func:`order_key`: receivers keep a message only if ``(t_ns, seq)`` is above the last one kept
  (time first, so a restarted publisher whose ``seq`` starts again at 0 is still accepted).
"""
from __future__ import annotations

import random
from dataclasses import dataclass

NEW, OLD, RESET = "new", "old", "reset"


# --------------------------------------------------------------------------- injection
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


# --------------------------------------------------------------------------- guards
def order_key(msg) -> tuple[int, int]:
    """Order of messages of one stream: simulated time, then sequence number."""
    return (msg.t_ns, msg.seq)


class ClockWatch:
    """New, old or reset, for the simulated times of a stream (states) seen by a receiver.

    A time above every earlier one is new. A time at or below the newest is old (a duplicate
    or an out-of-order message) - unless ``run`` old times in a row are strictly increasing
    among themselves: a whole stream running below the newest time is a clock that went back
    (its publisher restarted), and the watch starts over from it (reset, counted in
    ``resets``). An isolated late or duplicated message never forms such a run. A time of exactly
    0 below a positive newest time is a reset at once: motor_sim's clock starts at 0, and a
    restarted motor_sim holds its first state until a plan for it arrives.
    """

    def __init__(self, run: int = 5):
        self.run = max(1, int(run))
        self.newest: int | None = None
        self.resets = 0
        self._behind: list[int] = []

    def see(self, t_ns: int) -> str:
        if self.newest is None or t_ns > self.newest:
            self.newest = t_ns
            self._behind.clear()
            return NEW
        if t_ns == 0 and self.newest > 0:
            self.newest = 0
            self._behind.clear()
            self.resets += 1
            return RESET
        if self._behind and t_ns <= self._behind[-1]:
            self._behind.clear()
        self._behind.append(t_ns)
        if len(self._behind) >= self.run:
            self.newest = t_ns
            self._behind.clear()
            self.resets += 1
            return RESET
        return OLD

    def newest_usable(self, items, on_reset) -> tuple[object | None, int, int]:
        """The newest usable message of ``items`` (in arrival order; each has ``t_ns``), calling
        ``on_reset(msg)`` where the clock restarts: (message or None, old ones, usable ones
        passed over for a newer one)."""
        out, n_old, n_skipped = None, 0, 0
        for x in items:
            kind = self.see(x.t_ns)
            if kind == OLD:
                n_old += 1
                continue
            if kind == RESET:
                on_reset(x)
            if out is not None:
                n_skipped += 1
            out = x
        return out, n_old, n_skipped
