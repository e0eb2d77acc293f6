"""CPU placement of a realtime service's threads (Linux ``sched_setaffinity`` per thread).

On two cores the stack's four processes share the CPUs, and every wake-up of the 1 kHz loops that
lands on the planner's CPU interrupts its solve and cools its caches (measured here: the planner's
realtime tick ~1.5x its isolated one with the kernel placing threads, ~1.35x with its solver thread
alone on a CPU). With ``cpus.placement: auto`` and at least two CPUs available, the planner's main
thread (the solver) gets the last CPU to itself and every other thread of every service (motor_sim,
the interpolator, the recorder, all of Zenoh's threads, the planner's included) runs on the others.

Threads that Zenoh starts later inherit the affinity of the thread that starts them, so the
placement is applied again every ``REAPPLY_S`` by a small daemon thread. Lockstep runs, ``off``,
one CPU, or a platform without ``sched_setaffinity``: nothing is changed.
"""
from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

REAPPLY_S = 2.0


def split(available: set[int]) -> tuple[set[int], set[int]] | None:
    """(solver CPUs, other CPUs) of ``available``: the last CPU alone, the rest; None below 2."""
    cpus = sorted(available)
    if len(cpus) < 2:
        return None
    return {cpus[-1]}, set(cpus[:-1])


class Placement:
    """Where the threads of service ``service`` run; :meth:`apply` sets it for every thread."""

    def __init__(self, service: str, mode: str, placement: str):
        self.service = service
        self.cpus = None
        if mode == "realtime" and placement == "auto" and hasattr(os, "sched_setaffinity"):
            self.cpus = split(os.sched_getaffinity(0))
        self.applied = 0          #: threads whose affinity was set

    @property
    def active(self) -> bool:
        return self.cpus is not None

    def apply(self) -> None:
        if self.cpus is None:
            return
        solver, rest = self.cpus
        main = os.getpid()               # the main thread's id is the process id
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            return
        for tid in tids:
            want = solver if (self.service == "planner" and tid == main) else rest
            try:
                if os.sched_getaffinity(tid) != want:
                    os.sched_setaffinity(tid, want)
                    self.applied += 1
            except OSError:              # the thread ended meanwhile, or not permitted
                pass

    def start(self, stop: threading.Event) -> None:
        """Apply now and every ``REAPPLY_S`` until ``stop`` (a daemon thread)."""
        if self.cpus is None:
            return
        self.apply()
        solver, rest = self.cpus
        log.info("CPU placement: %s on CPU %s, other threads on %s",
                 "the solver thread" if self.service == "planner" else "no thread",
                 sorted(solver), sorted(rest))

        def loop():
            while not stop.wait(REAPPLY_S):
                self.apply()
        threading.Thread(target=loop, name="placement", daemon=True).start()
