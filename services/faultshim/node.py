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
import heapq
import json
import logging
import threading
import time

import zenoh

from shared.config import StackConfig
from shared.errors import WbmpcError
from shared.faults import FaultInjector, FaultSpec
from shared.messages import Diag
from shared.topics import Topics
from shared.transport import crc_attachment, zenoh_config

log = logging.getLogger(__name__)
DIAG_PERIOD_S = 0.2


def run(cfg: StackConfig, args: argparse.Namespace, stop: threading.Event) -> int:
    try:
        spec = FaultSpec(drop=args.drop, delay=args.delay, duplicate=args.duplicate,
                         reorder=args.reorder, truncate=args.truncate, flip=args.flip,
                         skip=args.skip)
    except ValueError as e:
        raise WbmpcError(f"faultshim: {e}") from None
    inj = FaultInjector(spec, seed=cfg.seed)
    topics = Topics(cfg.transport.namespace, cfg.transport.robot)
    src, dst = topics.key(args.src), topics.key(args.dst)
    if src == dst:
        raise WbmpcError(f"faultshim: --from and --to are the same key {src!r}")
    zenoh.init_log_from_env_or("error")
    zc = zenoh_config(cfg.transport, None)
    if args.listen:
        zc.insert_json5("listen/endpoints", json.dumps(args.listen))
    try:
        session = zenoh.open(zc)
    except Exception as e:  # zenoh.ZError: port in use, bad endpoint, ...
        raise WbmpcError(f"faultshim: cannot open the Zenoh session: {e}") from None
    out = session.declare_publisher(dst, congestion_control=zenoh.CongestionControl.BLOCK,
                                    express=True)
    diag_key = topics.diag(args.name)
    diag_pub = session.declare_publisher(diag_key)
    heap: list = []               # (release time, order, payload, attachment)
    order = [0]
    corrupted_sent = [0]          # published copies whose CRC attachment does not match them
    cv = threading.Condition()

    def on_sample(sample) -> None:
        att = sample.attachment
        att = att.to_bytes() if att is not None else None
        with cv:
            for t_rel, data, att in inj.feed(sample.payload.to_bytes(), time.monotonic(), att):
                heapq.heappush(heap, (t_rel, order[0], data, att))
                order[0] += 1
            cv.notify()

    def sender() -> None:
        while not stop.is_set():
            with cv:
                now = time.monotonic()
                for t_rel, data, att in inj.expired(now):
                    heapq.heappush(heap, (t_rel, order[0], data, att))
                    order[0] += 1
                due = []
                while heap and heap[0][0] <= now:
                    due.append(heapq.heappop(heap))
                if not due:
                    wait = min(heap[0][0] - now if heap else 0.01, 0.01)
                    cv.wait(max(wait, 0.0005))
                    continue
            for _, _, data, att in due:
                out.put(data, attachment=att)
                if att is not None and att != crc_attachment(data):
                    corrupted_sent[0] += 1

    def figures() -> dict:
        c = dict(inj.counts)
        c["corrupted"] = c["truncated"] + c["flipped"]
        c["corrupted_sent"] = corrupted_sent[0]
        c["queued"] = len(heap)
        c["matched"] = bool(out.matching_status.matching)
        return c

    def publish_diag(seq: int) -> None:
        data = Diag(seq=seq, t_ns=0, service=args.name, values=figures()).encode()
        diag_pub.put(data, attachment=crc_attachment(data))

    sub = session.declare_subscriber(src, on_sample)
    th = threading.Thread(target=sender, name="faultshim-sender", daemon=True)
    th.start()
    log.info("faultshim %s: %s -> %s with %s, seed %d", args.name, src, dst, spec, cfg.seed)
    seq = 0
    try:
        while not stop.wait(DIAG_PERIOD_S):
            publish_diag(seq)
            seq += 1
        sub.undeclare()
        th.join(2.0)
        publish_diag(seq)
        log.info("faultshim %s stopped: %s", args.name, figures())
        return 0
    finally:
        session.close()


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--from", dest="src", required=True, metavar="KEY",
                    help="key to read (a stack name such as plan, or a full key)")
    ap.add_argument("--to", dest="dst", required=True, metavar="KEY2",
                    help="key to republish on, e.g. faults/humanoid/plan")
    ap.add_argument("--drop", type=float, default=0.0, metavar="P", help="drop probability")
    ap.add_argument("--delay", type=float, default=0.0, metavar="S", help="added latency [s]")
    ap.add_argument("--duplicate", type=float, default=0.0, metavar="P", help="duplicate probability")
    ap.add_argument("--reorder", type=float, default=0.0, metavar="P",
                    help="probability that a message swaps with the next one")
    ap.add_argument("--truncate", type=float, default=0.0, metavar="P", help="truncation probability")
    ap.add_argument("--flip", type=float, default=0.0, metavar="P", help="one-bit-flip probability")
    ap.add_argument("--skip", type=int, default=0, metavar="N",
                    help="pass the first N messages untouched (the faults start after them)")
    ap.add_argument("--name", default="faultshim", help="name of its diag key (default faultshim)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="also listen on ENDPOINT, e.g. tcp/127.0.0.1:7460, so that other tools can "
                         "connect to the shim (repeatable)")
