"""Runs a campaign's remaining runs on Ray: a local instance, or an existing cluster.

Local (the default): ``ray.init`` with ``--workers N`` CPUs, no dashboard, every process on
127.0.0.1 (the node address is loopback: ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` keeps Ray from
replacing 127.0.0.1 by the host's routable address; usage statistics off), shut down at the end.
``--ray ADDRESS``: connect to a running cluster (``ray start --head`` ...); the cluster's nodes
must have wbmpc installed (and its derivative cache built for each dt, or they build it once).

``N`` workers (Ray actors of one CPU each) start once; each keeps its loaded NMPC between runs
(``worker.py``). The driver hands each worker its next run as soon as it returns one, in campaign
order, and stores every row as it arrives (``store.py``); rows do not depend on which worker ran
them or in which order they finished. Ctrl-C (or SIGTERM) stops handing out runs and waits for
the ones in progress (a second one drops them: they run again on ``--resume``).
"""
from __future__ import annotations

import os
import signal
import sys
import time
from typing import Callable

from shared.errors import WbmpcError


#: local Ray: its raylet must register within a fixed 30 s, which a loaded machine can miss
START_ATTEMPTS = 3


def _ray(local: bool):
    if local:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")   # the node address stays 127.0.0.1
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    import ray
    return ray


def _loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host.startswith("127.") or host == "::1"


def start(workers: int | None, address: str | None):
    """Connect to (``address``) or start (local, ``workers`` CPUs) Ray; returns (ray, workers).
    A loopback ``address`` stays loopback (Ray would replace 127.0.0.1 by the host's address)."""
    ray = _ray(address is None or _loopback(address))
    common = dict(include_dashboard=False, logging_level="WARNING", log_to_driver=False,
                  configure_logging=True)
    if address is None:
        n = workers or 1
        for attempt in range(1, START_ATTEMPTS + 1):
            try:
                ray.init(num_cpus=n, num_gpus=0, _node_ip_address="127.0.0.1",
                         object_store_memory=80 * 1024 * 1024, **common)
                return ray, n
            except Exception as e:     # Ray raises a bare Exception when its raylet registers late
                if "timed out during startup" not in str(e) or attempt == START_ATTEMPTS:
                    raise WbmpcError(f"the local Ray instance did not start: {e}") from None
                ray.shutdown()
                print(f"wbmpc campaign: Ray did not start within its 30 s (a loaded machine?); "
                      f"attempt {attempt + 1} of {START_ATTEMPTS}", file=sys.stderr, flush=True)
    ray.init(address=address, **{k: v for k, v in common.items() if k != "include_dashboard"})
    n = workers or int(ray.cluster_resources().get("CPU", 1))
    return ray, max(1, n)


class Stop:
    """SIGINT/SIGTERM: the first stops handing out runs, the second drops those in progress."""

    def __init__(self):
        self.count = 0
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._on)
        return self

    def _on(self, signum, frame) -> None:
        self.count += 1
        print(f"\nwbmpc campaign: {signal.Signals(signum).name}: "
              + ("finishing the runs in progress (again to drop them)" if self.count == 1 else
                 "dropping the runs in progress"), file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


def run_jobs(jobs: list, store, workers: int | None, address: str | None, max_runs: int | None,
             on_row: Callable[[dict], None], say: Callable[[str], None]) -> tuple[int, bool]:
    """Run ``jobs`` on Ray, storing each row; returns (rows stored, interrupted)."""
    from wbmpc.campaign.worker import Worker
    todo = list(jobs if max_runs is None else jobs[:max_runs])
    if not todo:
        return 0, False
    t0 = time.monotonic()
    ray, n = start(workers, address)
    where = f"Ray at {address}" if address else "a local Ray instance (127.0.0.1)"
    n = min(n, len(todo))
    try:
        remote = ray.remote(num_cpus=1)(Worker)
        actors = [remote.remote() for _ in range(n)]
        ray.get([a.ping.remote() for a in actors])
        say(f"{n} worker{'s' if n > 1 else ''} ready on {where} in {time.monotonic() - t0:.1f} s")
        stored = 0
        inflight = {}
        with Stop() as stop:
            def give(actor) -> None:
                if todo and not stop.count:
                    job = todo.pop(0)
                    inflight[actor.run.remote(job)] = (actor, job)
            for a in actors:
                give(a)
            while inflight and stop.count < 2:
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
                for ref in ready:
                    actor, job = inflight.pop(ref)
                    try:
                        row = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        raise WbmpcError(f"run {job.run_id}: the worker failed: {e}") from None
                    store.append(row)
                    stored += 1
                    on_row(row)
                    give(actor)
            return stored, bool(stop.count)
    finally:
        ray.shutdown()
