"""The recorder's step object: raw messages in, decimated and decoded, into the writer (no Zenoh).

:meth:`Recorder.offer` is the subscriber callback: it classifies the key and decimates by a
counter (:class:`services.recorder.policy.Decimator`) and queues only the kept ``(key, bytes)``,
so a message that will not be logged is never decoded. :meth:`Recorder.step` takes a batch from
the queue, decodes it (bad messages are counted and dropped) and logs it; :meth:`Recorder.flush`
sends the buffered columns and starts a new segment when one is due; :meth:`Recorder.finish`
logs the newest state even if the decimation skipped it (a recording ends where the stack
stopped) and closes the recording. The node (``node.py``) only wires these to Zenoh and a thread.
"""
from __future__ import annotations

import collections
import logging
import threading

from shared.config import RecorderConfig
from shared.errors import ConfigError, MessageError, WbmpcError
from shared.messages import MESSAGE_TYPES, decode

from services.recorder.policy import KINDS, Decimator, SegmentPolicy, level_of

log = logging.getLogger("recorder")
LIVE_FLUSH_S = 0.25        #: flush period when streaming to a viewer [s]


class MessageQueue:
    """Bounded FIFO of ``(key, bytes)`` between Zenoh callbacks and the writer thread.

    :meth:`push` never waits for the consumer: it appends or, when ``maxsize`` items are
    waiting, drops the new item and counts it. With a ``decimator`` it first asks it whether to
    keep the message at all (skipped ones are counted, not queued; the newest skipped state is
    kept aside, see :attr:`last_skipped_state`). The lock guards the decimation counters, the
    size check, the append and the counters between concurrent callbacks; the consumer never
    takes it.
    """

    def __init__(self, maxsize: int, decimator: Decimator | None = None):
        if maxsize < 1:
            raise ConfigError(f"recorder.queue_size = {maxsize}: must be >= 1")
        self.maxsize = int(maxsize)
        self.decimator = decimator
        self._q: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self.received = 0      #: items offered to push()
        self.skipped = 0       #: items the decimation did not keep
        self.dropped = 0       #: items dropped because the queue was full
        self.bytes = 0         #: payload bytes waiting in the queue
        #: (key, bytes) of the newest state, if the decimation skipped it (else None)
        self.last_skipped_state: tuple[str, bytes] | None = None

    def push(self, key: str, data: bytes) -> bool:
        """Enqueue ``(key, data)``; False if it was skipped or the queue is full (counted)."""
        with self._lock:
            self.received += 1
            if self.decimator is not None:
                kind = self.decimator.keep(key)
                if kind is None:
                    self.skipped += 1
                    if self.decimator.kind_of(key) == "state":
                        self.last_skipped_state = (key, data)
                    return False
                if kind == "state":
                    self.last_skipped_state = None
            if len(self._q) >= self.maxsize:
                self.dropped += 1
                return False
            self._q.append((key, data))
            self.bytes += len(data)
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
        if out:
            with self._lock:
                self.bytes -= sum(len(d) for _, d in out)
        return out

    def __len__(self) -> int:
        return len(self._q)


class Recorder:
    """Decimation, queue, decoding and logging around a writer (and its segments, if any).

    ``writer`` is a :class:`services.recorder.writer.RecordingWriter`; ``segments`` a
    :class:`services.recorder.segments.SegmentedRecording` (None for a live viewer).
    Call :meth:`offer` and :meth:`on_alive` from any thread, the rest from one thread.
    """

    def __init__(self, writer, queue_size: int, segments=None):
        self.writer = writer
        self.segments = segments
        self.queue = MessageQueue(queue_size, writer.decimator)
        self.bad_dropped = 0
        self.write_errors = 0
        self._bad_kinds: set[str] = set()
        self._alive_events: collections.deque = collections.deque()
        self.alive_found = 0
        self.alive_lost = 0

    # the Zenoh callback
    def offer(self, key: str, data: bytes) -> None:
        self.queue.push(key, data)

    on_sample = offer

    # the liveliness callback
    def on_alive(self, service: str, alive: bool) -> None:
        if alive:
            self.alive_found += 1
        else:
            self.alive_lost += 1
            log.warning("%s disappeared (liveliness token gone)", service)
        self._alive_events.append((service, alive))

    def counters(self) -> dict:
        """Diag values: received, skipped (decimated), dropped_queue, bad_dropped, logged,
        write_errors, queue_len, queue_mb (payload waiting), alive_found, alive_lost, received_<kind> and kept_<kind> for
        every kind of :data:`KINDS`, logged_<kind> for every message kind, and the segments'
        figures (segments, rotations, segments_deleted, rrd_bytes, rrd_bytes_deleted)."""
        q, d = self.queue, self.writer.decimator
        out = {"received": q.received, "skipped": q.skipped, "dropped_queue": q.dropped,
               "bad_dropped": self.bad_dropped, "logged": self.writer.logged,
               "write_errors": self.write_errors, "queue_len": len(q), "queue_mb": q.bytes / 1e6,
               "alive_found": self.alive_found, "alive_lost": self.alive_lost}
        for kind in KINDS:
            out[f"received_{kind}"] = d.offered[kind]
            out[f"kept_{kind}"] = d.kept[kind]
        for kind in MESSAGE_TYPES:
            out[f"logged_{kind}"] = self.writer.logged_by_kind.get(kind, 0)
        if self.segments is not None:
            out.update(self.segments.figures())
        return out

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
            self.writer.log(msg)
        except Exception:  # a logging bug must not stop the recording
            self.write_errors += 1
            if self.write_errors <= 3:
                log.exception("failed to log a %s message from %s", msg.KIND, key)

    def step(self, batch: int = 256) -> int:
        """Mark liveliness changes, decode and log up to ``batch`` queued messages; returns how
        many messages were taken from the queue."""
        while self._alive_events:
            try:
                self.writer.mark_alive(*self._alive_events.popleft())
            except Exception:  # a logging bug must not stop the recording
                self.write_errors += 1
                log.exception("failed to mark a liveliness change")
        items = self.queue.pop_many(batch)
        for key, data in items:
            self._handle(key, data)
        return len(items)

    def flush(self) -> None:
        """Send the buffered columns; start the next segment if the current one is due."""
        self.writer.flush()
        if self.segments is not None and self.segments.due(self.writer.latest_t_ns):
            self.segments.rotate(self.writer)

    def finish(self, timeout_s: float = 30.0) -> bool:
        """Log what is still queued and the newest (skipped) state, close the recording (False:
        data lost)."""
        while self.step():
            pass
        last = self.queue.last_skipped_state
        if last is not None:
            self._handle(*last)
            self.queue.last_skipped_state = None
        return self.writer.close(timeout_s=timeout_s)


def open_recorder(cfg: RecorderConfig, *, rrd: str | None = None, connect: str | None = None,
                  application_id: str = "wbmpc", recording_id: str | None = None,
                  state_every_ticks: int = 1) -> tuple[Recorder, float]:
    """(Recorder, its flush period [s]) writing segments of the file ``rrd`` or streaming to a
    viewer at ``connect``; a recording that cannot be opened is a WbmpcError. ``state_every_ticks``:
    the plant ticks between two published states (``shared.config.state_every_ticks``)."""
    from services.recorder.segments import SegmentedRecording      # Rerun: imported when needed
    from services.recorder.writer import RecordingWriter, open_recording
    ids = {"application_id": application_id, "recording_id": recording_id}
    flush_s = level_of(cfg).flush_s
    try:
        if rrd:
            seg = SegmentedRecording(rrd, SegmentPolicy.from_config(cfg), flush_s=flush_s, **ids)
            writer = RecordingWriter(seg.rec, cfg, state_every_ticks=state_every_ticks)
            return Recorder(writer, cfg.queue_size, seg), flush_s
        rec = open_recording(connect=connect, flush_s=LIVE_FLUSH_S, **ids)
        writer = RecordingWriter(rec, cfg, state_every_ticks=state_every_ticks)
        return Recorder(writer, cfg.queue_size), LIVE_FLUSH_S
    except (OSError, RuntimeError, ValueError) as e:
        raise WbmpcError(f"cannot open the recording: {e}") from None
