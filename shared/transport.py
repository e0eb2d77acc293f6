"""Zenoh transport shell shared by every node: sessions, publishers, decoding inboxes.

Only node shells and tools import this module; the numerical cores never do.
"""
from __future__ import annotations

import collections
import json
import logging
import threading
import time
from pathlib import Path
from typing import Callable

import zenoh

from shared.config import REPO_ROOT, TransportConfig
from shared.errors import MessageError, WbmpcError
from shared.messages import Diag, Message
from shared.topics import SERVICES, Topics

log = logging.getLogger(__name__)
_LISTENERS = ("planner", "interpolator", "motor_sim", "recorder")


def endpoint(cfg: TransportConfig, service: str) -> str:
    return f"tcp/{cfg.host}:{cfg.base_port + SERVICES.index(service)}"


def zenoh_config(cfg: TransportConfig, service: str | None) -> zenoh.Config:
    """Zenoh config for ``service`` (listens on its port) or for a tool (``None``: listens nowhere).

    If the template names endpoints itself (a multi-host deployment), they are kept as written.
    """
    path = Path(cfg.zenoh_config)
    if not path.is_absolute():
        path = REPO_ROOT / path
    zc = zenoh.Config.from_file(str(path))
    if json.loads(zc.get_json("listen/endpoints") or "[]") or json.loads(
            zc.get_json("connect/endpoints") or "[]"):
        return zc          # a template with explicit endpoints (several hosts) is used as it is
    listen = [endpoint(cfg, service)] if service in _LISTENERS else []
    connect = [endpoint(cfg, s) for s in _LISTENERS if s != service]
    zc.insert_json5("listen/endpoints", json.dumps(listen))
    zc.insert_json5("connect/endpoints", json.dumps(connect))
    return zc


class Inbox:
    """Thread-safe FIFO of decoded messages fed by a Zenoh subscriber callback.

    Bad messages are dropped and counted (``bad``), logged once per error kind. When the
    inbox is full the oldest message is dropped and counted (``overflow``).
    """

    def __init__(self, decoder: Callable[[bytes], Message], maxlen: int = 4096, name: str = ""):
        self._decoder = decoder
        self._q: collections.deque = collections.deque()
        self._maxlen = maxlen
        self._cv = threading.Condition()
        self.name = name
        self.bad = 0
        self.overflow = 0
        self.received = 0
        self._logged: set[str] = set()

    def push_bytes(self, data: bytes) -> None:
        try:
            msg = self._decoder(data)
        except MessageError as e:
            self.bad += 1
            kind = str(e).split(":")[0]
            if kind not in self._logged:
                self._logged.add(kind)
                log.warning("dropped bad message on %s: %s", self.name, e)
            return
        with self._cv:
            if len(self._q) >= self._maxlen:
                self._q.popleft()
                self.overflow += 1
            self._q.append(msg)
            self.received += 1
            self._cv.notify_all()

    def get(self, timeout: float | None = None) -> Message | None:
        """Oldest message, waiting up to ``timeout`` seconds (None if none came)."""
        with self._cv:
            if not self._q and not self._cv.wait_for(lambda: bool(self._q), timeout):
                return None
            return self._q.popleft()

    def drain(self) -> list[Message]:
        with self._cv:
            out = list(self._q)
            self._q.clear()
            return out

    def latest(self) -> Message | None:
        """Newest message, discarding older ones (None if empty)."""
        items = self.drain()
        return items[-1] if items else None

    def wait_for(self, pred: Callable[[Message], bool], timeout: float) -> Message | None:
        """Pop messages until one satisfies ``pred``; messages before it are discarded."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            msg = self.get(left)
            if msg is not None and pred(msg):
                return msg


class Node:
    """A Zenoh session of one service (or of a tool when ``service`` is None)."""

    def __init__(self, cfg: TransportConfig, service: str | None):
        zenoh.init_log_from_env_or("error")
        self.cfg = cfg
        self.service = service
        self.topics = Topics(cfg.namespace, cfg.robot)
        self.session = zenoh.open(zenoh_config(cfg, service))
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list = []
        self._token = None
        self._seq: dict[str, int] = collections.defaultdict(int)
        self._closed = False

    # -- publishing
    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            self._pubs[key] = pub
        return pub

    def next_seq(self, key: str) -> int:
        s = self._seq[key]
        self._seq[key] = s + 1
        return s

    def put(self, key: str, msg: Message) -> None:
        self.publisher(key).put(msg.encode())

    def put_raw(self, key: str, data: bytes) -> None:
        self.publisher(key).put(data)

    def wait_matching(self, key: str, timeout: float) -> bool:
        """Wait until some subscriber matches ``key`` (True) or ``timeout`` passes (False)."""
        pub = self.publisher(key)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.01)
        return pub.matching_status.matching

    # -- subscribing
    def inbox(self, key: str, decoder: Callable[[bytes], Message], maxlen: int = 4096) -> Inbox:
        box = Inbox(decoder, maxlen, name=key)
        self._subs.append(self.session.declare_subscriber(
            key, lambda s: box.push_bytes(s.payload.to_bytes())))
        return box

    def subscribe_raw(self, key: str, callback: Callable[[str, bytes], None]) -> None:
        self._subs.append(self.session.declare_subscriber(
            key, lambda s: callback(str(s.key_expr), s.payload.to_bytes())))

    # -- liveliness
    def announce(self) -> None:
        if self.service is None:
            raise WbmpcError("a tool session has no liveliness token")
        self._token = self.session.liveliness().declare_token(self.topics.alive(self.service))

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        out = set()
        for reply in self.session.liveliness().get(self.topics.alive_all, timeout=timeout):
            try:
                out.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
            except Exception:  # an error reply carries no key
                pass
        return out

    def wait_alive(self, services: set[str], timeout: float) -> set[str]:
        """Wait until every service in ``services`` is alive; returns those still missing."""
        deadline = time.monotonic() + timeout
        missing = set(services)
        while missing and time.monotonic() < deadline:
            missing -= self.alive_services(timeout=min(1.0, max(0.1, deadline - time.monotonic())))
            if missing:
                time.sleep(0.05)
        return missing

    def publish_diag(self, t_ns: int, values: dict) -> None:
        key = self.topics.diag(self.service or "tool")
        self.put(key, Diag(seq=self.next_seq(key), t_ns=t_ns, service=self.service or "tool",
                           values=values))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.session.close()
        except Exception:  # closing twice or after an interpreter shutdown
            pass
