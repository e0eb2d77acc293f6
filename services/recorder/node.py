"""Recorder node shell: Zenoh -> :class:`Recorder` (decimate on the raw bytes, queue) -> writer thread.

The subscriber callback is :meth:`Recorder.offer` (a counter and a bounded queue: it never blocks a
publisher, and what will not be logged is never decoded). The writer thread steps the recorder
(decode, log) and flushes it every ``flush_s`` of its level (more often to a live viewer), which
also rotates the segments. The main thread publishes the diag every ``DIAG_PERIOD_S`` (shared ticker); on stop it
closes the session, lets the thread drain the queue and closes the recording (footers written).
Liveliness changes of the services are marked in the recording. ``recorder.level: off``: nothing
is subscribed or written, the node only announces itself and publishes its diag.
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

from shared.config import StackConfig, state_every_ticks
from shared.errors import WbmpcError
from shared.ticker import Every, Ticker
from shared.transport import Node
from shared.service import freeze_gc

from services.recorder.core import open_recorder
from services.recorder.policy import level_of

log = logging.getLogger("recorder")
SERVICE = "recorder"
DIAG_PERIOD_S = 0.5        #: wall-clock period of the recorder's diag [s]
IDLE_S = 0.01              #: the writer thread's sleep when the queue is empty [s]
SWITCH_INTERVAL_S = 0.001  #: GIL switch interval: lets Zenoh callbacks in while the writer works


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    """Run the recorder until ``stop`` is set; returns the exit code."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        node = Node(cfg.transport, SERVICE)
    except Exception as e:  # zenoh.ZError: port in use, bad endpoint, ...
        raise WbmpcError(f"cannot open the Zenoh session: {e}") from None
    try:
        core, flush_s = (open_recorder(cfg.recorder, rrd=args.rrd, connect=args.connect,
                                       application_id=args.application_id, recording_id=args.recording_id,
                                       state_every_ticks=state_every_ticks(cfg))
                         if level_of(cfg.recorder) else (None, 0.0))
    except BaseException:
        node.close()
        raise
    done, errors = threading.Event(), []

    def write_loop() -> None:
        flush_due = Every(flush_s)
        flush_due()                                  # the first is due at once: nothing to send yet
        try:
            while True:
                n = core.step()
                if flush_due():
                    core.flush()
                if not n:
                    if done.is_set() and not len(core.queue):
                        return
                    time.sleep(IDLE_S)
        except BaseException as e:  # pragma: no cover - reported at the end
            errors.append(e)
            log.exception("writer thread failed")

    thread = threading.Thread(target=write_loop, name="recorder-writer", daemon=True)
    figures = (lambda: {"level": cfg.recorder.level, **core.counters()}) if core else \
        (lambda: {"level": "off"})
    t_ns = (lambda: core.writer.latest_t_ns) if core else (lambda: 0)
    try:
        if core is not None:
            thread.start()
            node.subscribe_raw(node.topics.everything, core.offer)
            node.watch_alive(core.on_alive)
        node.announce()
        log.info("garbage collector: %d set-up objects frozen", freeze_gc())
        log.info("recording %s (level %s) to %s", node.topics.everything, cfg.recorder.level,
                 args.rrd or args.connect) if core else log.info("recorder.level off: recording nothing")
        ticker = Ticker(DIAG_PERIOD_S)
        while ticker.wait(stop):
            node.publish_diag(t_ns(), figures())   # comes back through the subscription: logged too
        node.publish_diag(t_ns(), figures())
    finally:
        node.close()                      # stop subscribing
        if core is not None:
            t0 = time.monotonic()
            done.set()
            thread.join(60.0)
            complete = not thread.is_alive() and core.finish()   # drain, last state, close
            log.info("closed after draining in %.2f s (%s): %s", time.monotonic() - t0,
                     "complete" if complete else "INCOMPLETE, see above", core.counters())
    return 1 if errors else 0
