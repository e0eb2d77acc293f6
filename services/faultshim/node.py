"""Fault shim: subscribes to one key and republishes every message on another, with faults.

``python -m services.faultshim --from plan --to faults/humanoid/plan --drop 0.05 --delay 0.3
--duplicate 0.1 --reorder 0.1 --truncate 0.02 --flip 0.02 --seed 1 [--skip N] [--base-port P]
[--name NAME] [--listen ENDPOINT]``

A stream name (``shared.topics.STREAMS``: ``state``, ``plan``, ``setpoint``, ``cmd/velocity``,
``cmd/push``, ``control``) is taken relative to ``<ns>/<robot>/`` (``--from plan``); any other value
is a full Zenoh key (``--to faults/humanoid/plan``). A consumer reads the faulty stream with
``--remap plan=faults/humanoid/plan``. Choose a ``--to`` key outside ``<ns>/<robot>/**`` so
the recorder does not record the faulty copies.

The faults are those of :class:`shared.faults.FaultInjector`; the common ``--seed`` seeds them.
The payload's CRC-32 attachment (shared/transport.py) is forwarded unchanged, so the receiver
detects every truncated or bit-flipped copy. The shim is a tool session: it connects to every
service and announces no liveliness token; it listens on no port unless ``--listen ENDPOINT`` is
given (another tool, e.g. a test, can then connect to it: tools do not hear each other
otherwise). Its counters go out every 0.2 s as a Diag on ``<ns>/<robot>/diag/<name>``
(``received``, ``sent``, ``dropped``, ``duplicated``, ``truncated``, ``flipped``, ``reordered``,
``corrupted`` = truncated + flipped copies made, ``corrupted_sent`` = those of them published (a
copy still held back for reordering or delay when the shim stops is never published), ``queued``,
``matched``: whether a subscriber reads the output key) and are logged when it stops.
"""
from __future__ import annotations

import argparse
import logging
import threading
import time

from shared.config import StackConfig
from shared.errors import WbmpcError
from shared.faults import FaultInjector, FaultSpec
from shared.messages import Diag
from shared.transport import Node
from services.faultshim.core import FaultRelay

log = logging.getLogger(__name__)
DIAG_PERIOD_S = 0.2


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    try:
        spec = FaultSpec(drop=args.drop, delay=args.delay, duplicate=args.duplicate, reorder=args.reorder,
                         truncate=args.truncate, flip=args.flip, skip=args.skip)
    except ValueError as e:
        raise WbmpcError(f"faultshim: {e}") from None
    node = Node(cfg.transport, None, listen=args.listen)
    src, dst, diag_key = node.topics.key(args.src), node.topics.key(args.dst), node.topics.diag(args.name)
    if src == dst:
        raise WbmpcError(f"faultshim: --from and --to are the same key {src!r}")
    relay, cv = FaultRelay(FaultInjector(spec, seed=cfg.seed)), threading.Condition()

    def on_sample(_key: str, data: bytes, att: bytes | None) -> None:
        with cv:
            relay.feed(data, att, time.monotonic())
            cv.notify()

    def sender() -> None:
        while not stop.is_set():
            with cv:
                due = relay.due(time.monotonic())
                if not due:
                    cv.wait(max(relay.wait_s(time.monotonic()), 0.0005))
            for data, att in due:
                node.put_raw(dst, data, att)

    def publish_diag(seq: int) -> None:
        with cv:
            values = {**relay.figures(), "matched": bool(node.publisher(dst).matching_status.matching)}
        node.put(diag_key, Diag(seq=seq, t_ns=0, service=args.name, values=values))

    try:
        node.publisher(dst)
        node.subscribe_raw(src, on_sample, attachment=True)
        th = threading.Thread(target=sender, name="faultshim-sender", daemon=True)
        th.start()
        log.info("faultshim %s: %s -> %s with %s, seed %d", args.name, src, dst, spec, cfg.seed)
        seq = 0
        while not stop.wait(DIAG_PERIOD_S):
            publish_diag(seq)
            seq += 1
        th.join(2.0)
        publish_diag(seq)
        log.info("faultshim %s stopped: %s", args.name, relay.figures())
        return 0
    finally:
        node.close()
