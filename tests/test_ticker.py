"""The shared ticker (shared/ticker.py): absolute deadlines that never drift, overruns, re-bases."""
import random
import threading
import time

import pytest

from shared.errors import WbmpcError
from shared.ticker import Every, Rate, Ticker


class SimClock:
    """A simulated clock: ``sleep`` advances it by the time asked plus an oversleep of the test's
    choosing; ``work`` advances it by a loop body's duration."""

    def __init__(self, t0=100.0, oversleep=lambda: 0.0):
        self.now = t0
        self.oversleep = oversleep
        self.sleeps = []

    def __call__(self):
        return self.now

    def sleep(self, seconds, stop):
        assert seconds > 0
        self.sleeps.append(seconds)
        self.now += seconds + self.oversleep()

    def work(self, seconds):
        self.now += seconds


def test_kth_deadline_is_start_plus_k_periods_whatever_the_sleeps_and_the_work():
    rng = random.Random(3)
    period = 0.001
    clock = SimClock(oversleep=lambda: rng.uniform(0.0, 0.3 * period))
    tk = Ticker(period, clock=clock, sleep=clock.sleep)
    start = tk.start
    assert start == 100.0
    for k in range(1, 20001):
        clock.work(rng.uniform(0.0, 0.6 * period))        # body + oversleep < one period
        assert tk.wait()
        assert tk.deadline == start + k * period           # exactly: computed, not summed
        assert 0.0 <= clock.now - (start + k * period) <= 0.3 * period + 1e-9
    assert tk.overruns == 0 and tk.rebases == 0 and tk.ticks == 20000
    # no drift: after 20000 ticks of random bodies and oversleeps the loop is still on the grid
    assert clock.now - (start + 20000 * period) < period


def test_an_overrun_is_counted_and_the_grid_is_kept_within_the_rebase_limit():
    period = 0.01
    clock = SimClock()
    tk = Ticker(period, rebase_after_s=0.1, clock=clock, sleep=clock.sleep)
    start = tk.start
    wakes = []
    for k in range(1, 11):
        clock.work(0.035 if k == 3 else 0.001)             # tick 3's body takes 3.5 periods
        tk.wait()
        wakes.append(clock.now)
    assert tk.overruns == 3 and tk.rebases == 0
    # deadlines 3 to 5 (start + 30 .. 50 ms) had passed when waited for: those ticks ran at once,
    # right after their bodies; from deadline 6 on the loop is back on the original grid
    assert wakes[2:5] == pytest.approx([start + 0.055, start + 0.056, start + 0.057], abs=1e-9)
    for k in range(6, 11):
        assert wakes[k - 1] == pytest.approx(start + k * period, abs=1e-9)


def test_far_behind_it_rebases_instead_of_bursting():
    period = 0.001
    clock = SimClock()
    tk = Ticker(period, rebase_after_s=0.1, clock=clock, sleep=clock.sleep)
    for _ in range(5):
        tk.wait()
    clock.work(0.5)                                         # a 0.5 s stall (e.g. swapped out)
    assert tk.wait()
    t_rebase = clock.now
    assert tk.overruns == 1 and tk.rebases == 1
    for k in range(1, 6):                                   # the new grid starts where it resumed
        tk.wait()
        assert clock.now == pytest.approx(t_rebase + k * period, abs=1e-9)
    assert tk.overruns == 1                                  # no burst of 500 late ticks


def test_rebase_zero_degrades_to_a_lower_rate_and_none_runs_every_tick():
    period = 0.01
    clock = SimClock()
    slow = Ticker(period, rebase_after_s=0.0, clock=clock, sleep=clock.sleep)
    for _ in range(10):
        clock.work(0.015)                                   # every body is 1.5 periods
        slow.wait()
    assert slow.overruns == 10 and slow.rebases == 10 and clock.sleeps == []
    clock = SimClock()
    every = Ticker(period, rebase_after_s=None, clock=clock, sleep=clock.sleep)
    clock.work(1.0005)
    for _ in range(100):                                    # 100 missed ticks run back to back
        every.wait()
    assert every.overruns == 100 and every.rebases == 0 and clock.sleeps == []
    assert every.deadline == every.start + 100 * period


def test_wait_at_is_a_one_off_deadline_after_the_start():
    clock = SimClock()
    tk = Ticker(0.05, rebase_after_s=None, clock=clock, sleep=clock.sleep)
    assert tk.wait(at=0.123)
    assert clock.now == pytest.approx(tk.start + 0.123, abs=1e-9)
    assert tk.overruns == 0
    tk.wait()                                  # the grid's own next deadline (start + 50 ms) has passed
    assert clock.now == pytest.approx(tk.start + 0.123, abs=1e-9) and tk.overruns == 1
    tk.wait()
    tk.wait()
    assert clock.now == pytest.approx(tk.start + 0.15, abs=1e-9)


def test_stop_interrupts_the_wait_on_the_real_clock():
    stop = threading.Event()
    tk = Ticker(10.0)
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert tk.wait(stop) is False
    assert time.monotonic() - t0 < 2.0


def test_real_clock_paces_at_the_period_loosely():
    period, n = 0.005, 40
    tk = Ticker(period)
    for _ in range(n):
        assert tk.wait()
    elapsed = time.monotonic() - tk.start
    assert elapsed >= n * period
    assert elapsed < n * period + 0.5                       # loose: a shared, loaded machine


def test_a_non_positive_period_is_an_error():
    with pytest.raises(WbmpcError, match="must be > 0"):
        Ticker(0.0)


def test_every_and_rate_follow_their_clock():
    clock = SimClock(t0=0.0)
    due = Every(0.195, clock=clock)
    hits = []
    for i in range(100):                                    # 1 s in 10 ms steps
        hits.append(due())
        clock.work(0.01)
    assert sum(hits) == 5 and hits[0]
    rate = Rate(1.0, clock=clock)
    clock.work(0.5)
    assert rate(40) == 0.0                                  # no full window yet
    clock.work(0.6)
    assert rate(100) == pytest.approx(100 / 1.1)
