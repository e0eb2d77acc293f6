"""The one pacing mechanism of every realtime loop: an absolute-deadline ticker.

Tick 0 is due at ``start``; after a re-base at ``b`` the k-th tick after it is due at
``b + k * period`` (computed from k, not summed, so the deadlines never drift). :meth:`Ticker.wait`
sleeps until the next deadline. A deadline already past when ``wait`` is called is an overrun
(counted; the tick runs at once). More than ``rebase_after_s`` behind, the ticker re-bases on
the present instead of running the missed ticks back to back in a burst (``rebases``);
``rebase_after_s = 0`` re-bases on every overrun (a slow loop degrades to a lower rate), None
never re-bases (every tick runs, late ones at once).

The clock and the sleep are injectable (tests drive a simulated clock); by default they are
``time.monotonic`` and ``time.sleep`` for waits up to ``SHORT_SLEEP_S``, ``stop.wait`` for longer
ones (a stop interrupts those).
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from shared.errors import WbmpcError


SHORT_SLEEP_S = 0.02    #: waits up to this long are a plain sleep, longer ones wait on the stop event


def _sleep(seconds: float, stop: threading.Event | None) -> None:
    """A short wait is ``time.sleep`` (a 1 kHz loop's: ~5 us of CPU against ~30 us for an
    ``Event.wait``, which builds a Condition waiter each time); a stop set meanwhile is seen at
    the deadline, at most ``SHORT_SLEEP_S`` later. A longer wait returns as soon as ``stop`` is set."""
    if stop is not None and seconds > SHORT_SLEEP_S:
        stop.wait(seconds)
    else:
        time.sleep(seconds)


class Ticker:
    """Absolute deadlines ``base + k * period`` [s of ``clock``]; overruns and re-bases counted."""

    def __init__(self, period_s: float, rebase_after_s: float | None = 0.1,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float, threading.Event | None], None] = _sleep,
                 start: float | None = None):
        if not period_s > 0:
            raise WbmpcError(f"ticker period {period_s!r}: must be > 0 [s]")
        self.period = float(period_s)
        self.rebase_after_s = rebase_after_s
        self._clock = clock
        self._sleep = sleep
        self.start = clock() if start is None else float(start)
        self._base = self.start
        self._k = 0
        self.ticks = 0          #: deadlines waited for
        self.overruns = 0       #: deadlines already past when waited for
        self.rebases = 0        #: re-bases on the present after falling far behind

    @property
    def deadline(self) -> float:
        """The deadline of the current tick [s]."""
        return self._base + self._k * self.period

    def wait(self, stop: threading.Event | None = None, at: float | None = None) -> bool:
        """Sleep until the next deadline (or ``start + at`` seconds, a one-off deadline off the
        grid, e.g. the last point of a profile). False if ``stop`` was set before it came."""
        self.ticks += 1
        if at is None:
            self._k += 1
            deadline = self.deadline
        else:
            deadline = self.start + float(at)
        now = self._clock()
        if now > deadline:
            self.overruns += 1
            if self.rebase_after_s is not None and now - deadline > self.rebase_after_s:
                self.rebases += 1
                self._base, self._k = now, 0
            return stop is None or not stop.is_set()
        while (left := deadline - self._clock()) > 0:
            if stop is not None and stop.is_set():
                return False
            self._sleep(left, stop)
        return stop is None or not stop.is_set()


class Every:
    """``due()`` is True at most once per ``period_s`` of ``clock`` (the first call is due): the
    pacing of diag messages inside a loop paced by something else."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic):
        self.period = float(period_s)
        self._clock = clock
        self._next: float | None = None

    def __call__(self) -> bool:
        now = self._clock()
        if self._next is not None and now < self._next:
            return False
        self._next = now + self.period
        return True


class Rate:
    """Events per second of ``clock``, updated over windows of at least ``window_s``:
    ``rate(count)`` with the running count of events gives the rate of the last full window."""

    def __init__(self, window_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.window = float(window_s)
        self._clock = clock
        self._t0 = clock()
        self._n0 = 0
        self.hz = 0.0

    def __call__(self, count: int) -> float:
        now = self._clock()
        if now - self._t0 >= self.window:
            self.hz = (count - self._n0) / (now - self._t0)
            self._t0, self._n0 = now, count
        return self.hz
