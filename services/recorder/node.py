"""Recorder node shell: Zenoh subscription -> bounded queue -> writer thread -> Rerun.

The subscriber callback only appends ``(key, bytes)`` to a bounded queue (dropping and counting
when it is full), so a slow recording never blocks a publisher. A writer thread decodes
(bad messages are counted and dropped) and hands the messages to
:class:`services.recorder.writer.RecordingWriter`. The main thread publishes the recorder's diag
every ``DIAG_PERIOD_S`` and waits for the stop event; on stop it closes the Zenoh session, lets
the writer drain the queue and closes the recording (an ``.rrd`` file then has its footer).

Gaps: the recorder watches the services' liveliness tokens (``<ns>/<robot>/alive/*``); every
appearance and disappearance (a crash, a restart under the supervisor) is marked in the recording
(:meth:`RecordingWriter.mark_alive`) and counted (``alive_found``, ``alive_lost``). These marks go
through their own small unbounded list, so a full message queue never loses one.
"""
from __future__ import annotations

import argparse
import collections
import logging
import sys
import threading
import time

from shared.config import StackConfig
from shared.errors import MessageError, WbmpcError
from shared.messages import MESSAGE_TYPES, decode
from shared.transport import Node

from services.recorder.writer import RecordingWriter, open_recording

log = logging.getLogger("recorder")

SERVICE = "recorder"
DIAG_PERIOD_S = 0.5        #: wall-clock period of the recorder's diag [s]
FLUSH_PERIOD_S = 0.5       #: wall-clock period of sending buffered columns to the sinks [s]
BATCH = 256                #: messages the writer takes from the queue at a time
SWITCH_INTERVAL_S = 0.001  #: GIL switch interval: lets Zenoh callbacks in while the writer works


class MessageQueue:
    """Bounded FIFO of ``(key, bytes)`` between Zenoh callbacks and the writer thread.

    :meth:`push` never waits for the consumer: it appends or, when ``maxsize`` items are
    waiting, drops the new item and counts it. The lock only guards the size check, the append
    and the counters between concurrent callbacks; the consumer never takes it.
    """

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError("queue size must be positive")
        self.maxsize = int(maxsize)
        self._q: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self.received = 0      #: items offered to push()
        self.dropped = 0       #: items dropped because the queue was full

    def push(self, key: str, data: bytes) -> bool:
        """Enqueue ``(key, data)``; False (and counted) if the queue is full."""
        with self._lock:
            self.received += 1
            if len(self._q) >= self.maxsize:
                self.dropped += 1
                return False
            self._q.append((key, data))
            return True

    def pop_many(self, n: int) -> list[tuple[str, bytes]]:
        """Up to ``n`` oldest items (possibly none), without waiting."""
        out = []
        q = self._q
        try:
            for _ in range(n):
                out.append(q.popleft())       # deque.popleft is atomic
        except IndexError:
            pass
        return out

    def __len__(self) -> int:
        return len(self._q)


class Recorder:
    """Queue + writer thread around a :class:`RecordingWriter` (no Zenoh; see :func:`run`)."""

    def __init__(self, writer: RecordingWriter, queue_size: int):
        self.writer = writer
        self.queue = MessageQueue(queue_size)
        self.bad_dropped = 0
        self.write_errors = 0
        self._bad_kinds: set[str] = set()
        self._alive_events: collections.deque = collections.deque()
        self.alive_found = 0
        self.alive_lost = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # the Zenoh callback
    def on_sample(self, key: str, data: bytes) -> None:
        self.queue.push(key, data)

    # the liveliness callback
    def on_alive(self, service: str, alive: bool) -> None:
        if alive:
            self.alive_found += 1
        else:
            self.alive_lost += 1
            log.warning("%s disappeared (liveliness token gone)", service)
        self._alive_events.append((service, alive))

    def counters(self) -> dict:
        """Diag values: received, dropped_queue, bad_dropped, logged, write_errors, queue_len and
        logged_<kind> for every message kind (state, plan, setpoint, cmd_velocity, ...)."""
        out = {"received": self.queue.received, "dropped_queue": self.queue.dropped,
               "bad_dropped": self.bad_dropped, "logged": self.writer.logged,
               "write_errors": self.write_errors, "queue_len": len(self.queue),
               "alive_found": self.alive_found, "alive_lost": self.alive_lost}
        for kind in MESSAGE_TYPES:
            out[f"logged_{kind}"] = self.writer.logged_by_kind.get(kind, 0)
        return out

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    def _handle(self, key: str, data: bytes) -> None:
        try:
            msg = decode(data)
        except MessageError as e:
            self.bad_dropped += 1
            kind = str(e).split(":")[0]
            if kind not in self._bad_kinds:
                self._bad_kinds.add(kind)
                log.warning("dropped bad message on %s: %s", key, e)
            return
        try:
            self.writer.write(msg)
        except Exception:  # a logging bug must not stop the recording
            self.write_errors += 1
            if self.write_errors <= 3:
                log.exception("failed to log a %s message from %s", msg.KIND, key)

    def _run(self) -> None:
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        try:
            while True:
                while self._alive_events:
                    try:
                        self.writer.mark_alive(*self._alive_events.popleft())
                    except Exception:  # a logging bug must not stop the recording
                        self.write_errors += 1
                        log.exception("failed to mark a liveliness change")
                items = self.queue.pop_many(BATCH)
                for key, data in items:
                    self._handle(key, data)
                now = time.monotonic()
                if now >= next_flush:
                    self.writer.flush()
                    next_flush = now + FLUSH_PERIOD_S
                if not items:
                    if self._stop.is_set() and not len(self.queue):
                        break
                    time.sleep(0.002)
        except BaseException as e:  # pragma: no cover - reported by stop()
            self.error = e
            log.exception("writer thread failed")

    def stop(self, timeout_s: float = 60.0) -> bool:
        """Drain the queue, stop the writer thread and close the recording (False: data lost)."""
        self._stop.set()
        drained = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("writer thread did not finish draining in %.0f s", timeout_s)
                drained = False
        return self.writer.close() and drained


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    """Run the recorder until ``stop`` is set; returns the exit code."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        node = Node(cfg.transport, SERVICE)
    except Exception as e:  # zenoh.ZError: port in use, bad endpoint, ...
        raise WbmpcError(f"cannot open the Zenoh session: {e}") from None
    try:
        try:
            rec = open_recording(rrd=args.rrd, connect=args.connect,
                                 application_id=args.application_id, recording_id=args.recording_id)
        except (OSError, RuntimeError, ValueError) as e:
            raise WbmpcError(f"cannot open the recording: {e}") from None
        writer = RecordingWriter(rec, cfg.recorder)
    except BaseException:
        node.close()
        raise
    recorder = Recorder(writer, cfg.recorder.queue_size)
    recorder.start()
    try:
        node.subscribe_raw(node.topics.everything, recorder.on_sample)
        node.watch_alive(recorder.on_alive)
        node.announce()
        log.info("recording %s to %s", node.topics.everything, args.rrd or args.connect)
        while not stop.wait(DIAG_PERIOD_S):
            # our own diag comes back through the subscription and is logged once, like any
            # other diag: publishing is time-driven, so this forms no loop
            node.publish_diag(writer.latest_t_ns, recorder.counters())
        node.publish_diag(writer.latest_t_ns, recorder.counters())
    finally:
        node.close()                      # stop subscribing
        t0 = time.monotonic()
        complete = recorder.stop()        # drain, flush, close the recording
        log.info("closed after draining in %.2f s (%s): %s", time.monotonic() - t0,
                 "complete" if complete else "INCOMPLETE, see above", recorder.counters())
    return 0 if recorder.error is None else 1
