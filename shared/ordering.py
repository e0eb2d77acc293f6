"""Order of the messages of one stream, as every receiver sees them (pure).

- :func:`order_key`: receivers keep a message only if ``(t_ns, seq)`` is above the last one kept
  (time first, so a restarted publisher whose ``seq`` starts again at 0 is still accepted).
- :class:`ClockWatch` sorts the simulated times of a stream into new, old (duplicate or out of
  order) and reset (the publisher's clock restarted, e.g. a restarted motor_sim starts at t = 0).
"""
from __future__ import annotations

NEW, OLD, RESET = "new", "old", "reset"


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
