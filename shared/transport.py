"""Zenoh transport shell shared by every node: sessions, publishers, decoding inboxes.

Only node shells and tools import this module; the numerical cores never do.

Integrity: :meth:`Node.put` attaches the CRC-32 of the payload (4 bytes, little endian, as the
Zenoh attachment); an :class:`Inbox` drops and counts (``bad``) a payload whose CRC does not match,
so a corrupted message is caught even where it still decodes. Payloads without that attachment
(``put_raw``, other tools) are only validated by decoding.

Remapping: ``Node(..., remap=["plan=KEY"])`` makes :meth:`Node.inbox` subscribe to ``KEY`` instead of
the stack key ``<ns>/<robot>/plan`` (e.g. to read through the fault shim, services/faultshim).
"""
from __future__ import annotations

import collections
import gc
import json
import logging
import os
import secrets
import threading
import time
import zlib
from pathlib import Path
from typing import Callable

#: Zenoh's async runtimes (rx, tx, app, acc, net) with one worker thread each instead of its
#: defaults: a service moves a few kHz of small messages, and fewer workers mean fewer cross-thread
#: wake-ups per message (measured here: ~25 % less CPU for a 1 kHz receive-and-reply session).
#: Read by Zenoh when the first session opens; an ZENOH_RUNTIME set in the environment wins.
ZENOH_RUNTIME = ("(rx: (worker_threads: 1), tx: (worker_threads: 1), app: (worker_threads: 1), "
                 "acc: (worker_threads: 1), net: (worker_threads: 1))")
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)

import zenoh  # noqa: E402  (after ZENOH_RUNTIME is set)

from shared.config import REPO_ROOT, TransportConfig
from shared.errors import ConfigError, MessageError, WbmpcError
from shared.messages import Diag, Message, crc_attachment
from shared.topics import SERVICES, Topics

log = logging.getLogger(__name__)
_LISTENERS = ("planner", "interpolator", "motor_sim", "recorder")


def sample_crc(sample) -> int | None:
    """The CRC-32 carried by a sample's attachment (None if it has none of 4 bytes)."""
    att = sample.attachment
    if att is None:
        return None
    b = att.to_bytes()
    return int.from_bytes(b, "little") if len(b) == 4 else None


def parse_remap(items, topics: Topics) -> dict[str, str]:
    """``["plan=KEY", ...]`` -> {stack key of ``plan``: KEY} (``NAME`` relative to ``<ns>/<robot>/``)."""
    out = {}
    for item in items or ():
        name, sep, key = str(item).partition("=")
        if not sep or not name.strip() or not key.strip():
            raise WbmpcError(f"--remap {item!r}: expected NAME=KEY, e.g. plan=faults/humanoid/plan")
        out[f"{topics.ns}/{topics.robot}/{name.strip()}"] = key.strip()
    return out


ACL_OVERLAY = REPO_ROOT / "deploy" / "zenoh" / "acl.json5"
USERS = (*SERVICES, "tool")     #: Zenoh usernames (transport.acl): one per service, "tool" for tools


def user_of(service: str | None) -> str:
    """Zenoh username of a session: its service name, "tool" for tools and scripts."""
    return service if service in SERVICES else "tool"


def write_credentials(path: str | Path) -> Path:
    """Write a fresh "user:password" dictionary (a random password per user of USERS), mode 0600."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)                 # also when the file existed with another mode
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{u}:{secrets.token_urlsafe(24)}\n" for u in USERS))
    return path


def read_credentials(path: str | Path) -> dict[str, str]:
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise ConfigError(f"transport.credentials: cannot read {path}: {e.strerror}") from None
    out = {}
    for n, line in enumerate(lines, 1):
        user, sep, pwd = line.strip().partition(":")
        if line.strip() and (not sep or not user or not pwd):
            raise ConfigError(f"{path}:{n}: expected user:password")
        if sep:
            out[user] = pwd
    return out


def endpoint(cfg: TransportConfig, service: str) -> str:
    return f"tcp/{cfg.host}:{cfg.base_port + SERVICES.index(service)}"


def zenoh_config(cfg: TransportConfig, service: str | None) -> zenoh.Config:
    """Zenoh config for ``service`` (listens on its port) or for a tool (``None``: listens nowhere).

    If the template names endpoints itself (a multi-host deployment), they are kept as written.
    """
    zc = zenoh.Config.from_file(str(_repo_path(cfg.zenoh_config)))
    if not (json.loads(zc.get_json("listen/endpoints") or "[]") or json.loads(
            zc.get_json("connect/endpoints") or "[]")):
        # a template with explicit endpoints (several hosts) is used as it is
        listen = [endpoint(cfg, service)] if service in _LISTENERS else []
        dial = _LISTENERS
        if cfg.acl and service in _LISTENERS:
            # user/password identifies only the dialing side: a service dials only the services
            # after it, so the planner's plans and the commander's commands carry a known username
            dial = _LISTENERS[_LISTENERS.index(service) + 1:]
        connect = [endpoint(cfg, s) for s in dial if s != service]
        zc.insert_json5("listen/endpoints", json.dumps(listen))
        zc.insert_json5("connect/endpoints", json.dumps(connect))
    for prio in QUEUED_PRIORITIES:      # the periodic streams' lanes (see publisher_qos)
        zc.insert_json5(f"transport/link/tx/queue/size/{prio}", str(QUEUE_BATCHES))
    if cfg.acl:
        _apply_acl(zc, cfg, service)
    return zc


#: batches each link queues on the lanes of the periodic streams before a DROP message waits
#: (``wait_before_drop``, 1 ms) and is dropped: Zenoh's default is 2, and an express message is a
#: batch of its own, so on a loaded 2-core machine a sending thread that is not scheduled for 2 ms
#: would drop states. 16 covers 16 ms of that at 1 kHz; a consumer that stops reading fills them
#: (and the kernel's socket buffers) and then loses messages, its producer does not wait.
QUEUE_BATCHES = 16
QUEUED_PRIORITIES = ("real_time", "interactive_high", "data_low")


def _repo_path(p: str) -> Path:
    path = Path(p)
    return path if path.is_absolute() else REPO_ROOT / path


def _apply_acl(zc: zenoh.Config, cfg: TransportConfig, service: str | None) -> None:
    """usrpwd credentials of ``service`` and, on listeners, the dictionary and deploy/zenoh/acl.json5."""
    if not cfg.credentials:
        raise ConfigError("transport.acl is true but transport.credentials is empty: give the "
                          "user:password dictionary of the run (wbmpc/stack.py writes one per run)")
    path = _repo_path(cfg.credentials)
    user = user_of(service)
    creds = read_credentials(path)
    if user not in creds:
        raise ConfigError(f"{path}: no password for Zenoh user {user!r}")
    auth = {"user": user, "password": creds[user]}
    if service in _LISTENERS:
        auth["dictionary_file"] = str(path)
        zc.insert_json5("access_control",
                        zenoh.Config.from_file(str(ACL_OVERLAY)).get_json("access_control"))
    zc.insert_json5("transport/auth/usrpwd", json.dumps(auth))


def session_facts(node: "Node") -> dict:
    """Diag-ready facts (flat scalars) of ``node``'s Zenoh session: its zid and config_facts() of
    the config it was opened with."""
    return {"zenoh_zid": str(node.session.info.zid()), **config_facts(node.zconfig)}


def config_facts(zc: zenoh.Config) -> dict:
    """Mode, listen/connect endpoints (space-separated), scouting flags (unset = zenoh's default,
    on), access control and username of a Zenoh config. Never the password."""
    def get(key):
        try:
            return json.loads(zc.get_json(key))
        except Exception:  # absent key
            return None

    mode = get("mode") or "peer"

    def endpoints(key):
        v = get(key)
        if isinstance(v, dict):          # per-mode form {router: [...], peer: [...]}
            v = v.get(mode)
        return " ".join(str(e) for e in (v or []))

    return {"zenoh_mode": str(mode),
            "zenoh_listen": endpoints("listen/endpoints"),
            "zenoh_connect": endpoints("connect/endpoints"),
            "zenoh_multicast_scouting": get("scouting/multicast/enabled") is not False,
            "zenoh_gossip_scouting": get("scouting/gossip/enabled") is not False,
            "zenoh_acl": get("access_control/enabled") is True,
            "zenoh_user": str(get("transport/auth/usrpwd/user") or "")}


class Inbox:
    """Thread-safe FIFO of decoded messages fed by a Zenoh subscriber callback.

    Bad messages (undecodable, or whose CRC-32 attachment does not match) are dropped and
    counted (``bad``), logged once per error kind. When the
    inbox is full the oldest message is dropped and counted (``overflow``).

    Hot path (1 kHz): the callback (on Zenoh's Python callback thread) decodes and appends under a
    plain lock; a consumer blocked in
    :meth:`get` sleeps on a second lock (``_wake``, held while there is nothing new) that the
    callback releases only when a consumer is waiting, so a wake-up is one C-level lock hand-over
    (no Condition: no per-wait lock allocation, no Python-level waiter list).
    """

    def __init__(self, decoder: Callable[[bytes], Message], maxlen: int = 4096, name: str = ""):
        self._decoder = decoder
        self._q: collections.deque = collections.deque()
        self._maxlen = maxlen
        self._lock = threading.Lock()         # guards _q, _waiting and the counters
        self._wake = threading.Lock()         # held while no consumer needs waking
        self._wake.acquire()
        self._waiting = False
        self.name = name
        self.bad = 0
        self.overflow = 0
        self.received = 0
        self._logged: set[str] = set()

    def push_bytes(self, data: bytes, crc: int | None = None) -> None:
        try:
            if crc is not None and zlib.crc32(data) != crc:
                raise MessageError(f"checksum: CRC-32 {zlib.crc32(data):08x} of {len(data)} bytes, "
                                   f"the sender's is {crc:08x}")
            msg = self._decoder(data)
        except MessageError as e:
            with self._lock:
                self.bad += 1
            kind = str(e).split(":")[0]
            if kind not in self._logged:
                self._logged.add(kind)
                log.warning("dropped bad message on %s: %s", self.name, e)
            return
        with self._lock:
            q = self._q
            if len(q) >= self._maxlen:
                q.popleft()
                self.overflow += 1
            q.append(msg)
            self.received += 1
            if self._waiting and self._wake.locked():   # only producers release, under _lock
                self._wake.release()

    def push_sample(self, s) -> None:
        """:meth:`push_bytes` of a Zenoh sample: its payload, and the CRC-32 its attachment carries."""
        att = s.attachment
        crc = att.to_bytes() if att is not None else b""
        self.push_bytes(s.payload.to_bytes(), int.from_bytes(crc, "little") if len(crc) == 4 else None)

    def get(self, timeout: float | None = None) -> Message | None:
        """Oldest message, waiting up to ``timeout`` seconds (None if none came)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                if self._q:
                    self._waiting = False
                    return self._q.popleft()
                self._waiting = True
            # a push from here on releases _wake; a stale release only costs one more turn
            if deadline is None:
                self._wake.acquire()
                continue
            left = deadline - time.monotonic()
            if left <= 0 or not self._wake.acquire(timeout=left):
                with self._lock:
                    self._waiting = False
                    return self._q.popleft() if self._q else None

    def drain(self) -> list[Message]:
        with self._lock:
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


class RingInbox(Inbox):
    """An :class:`Inbox` whose samples wait in a Zenoh ring channel (in Zenoh, no Python thread,
    no GIL) and are checked and decoded only when the consumer takes them: for a loop that
    drains a fast stream once per tick (the planner's states at ~100 Hz, motor_sim's
    setpoints once per 1 ms tick). The ring keeps the newest ``capacity`` samples; older ones
    are dropped inside Zenoh (not counted: ``overflow`` stays 0). ``received`` and ``bad``
    count what was taken. :meth:`get` polls (``POLL_S``): for occasional waits, not a 1 kHz
    wake-up (use :class:`Inbox` there)."""

    POLL_S = 0.0005

    def __init__(self, decoder: Callable[[bytes], Message], capacity: int, name: str = ""):
        super().__init__(decoder, maxlen=max(4096, capacity), name=name)
        self.capacity = int(capacity)
        self._sub = None

    def attach(self, subscriber) -> None:
        self._sub = subscriber

    def detach(self):
        """The subscriber this inbox reads (None if none); from here on it reads nothing."""
        sub, self._sub = self._sub, None
        return sub

    def _pull(self) -> None:
        sub = self._sub
        if sub is None:
            return
        while True:
            try:
                s = sub.try_recv()
            except zenoh.ZError:       # the session is closing
                return
            if s is None:
                return
            self.push_sample(s)

    def get(self, timeout: float | None = None) -> Message | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._pull()
            with self._lock:
                if self._q:
                    return self._q.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(self.POLL_S)

    def drain(self) -> list[Message]:
        self._pull()
        return super().drain()


class CpuMeter:
    """CPU time of this process (every thread, Zenoh's included) per wall second.

    :meth:`figures` returns ``cpu_cores`` over the interval since the previous call (since the
    meter was made, on the first), ``cpu_s`` (CPU seconds) and ``cpu_wall_s`` (wall seconds)
    since the meter was made, so a reader can also form the figure over any window of diags."""

    def __init__(self):
        self._wall0 = self._wall = time.monotonic()
        self._cpu0 = self._cpu = time.process_time()

    def figures(self) -> dict:
        wall, cpu = time.monotonic(), time.process_time()
        dw = wall - self._wall
        cores = (cpu - self._cpu) / dw if dw > 0 else 0.0
        self._wall, self._cpu = wall, cpu
        return {"cpu_cores": cores, "cpu_s": cpu - self._cpu0, "cpu_wall_s": wall - self._wall0}


#: the last name of a key whose messages are periodic: a newer one replaces a lost one, so a
#: consumer that stops reading (a stalled recorder, a tool session) must never hold up the
#: producer's loop; they are dropped for that consumer instead (CongestionControl.DROP)
PERIODIC = {"state": zenoh.Priority.REAL_TIME, "setpoint": zenoh.Priority.REAL_TIME,
            "plan": zenoh.Priority.INTERACTIVE_HIGH}


def publisher_qos(key: str, service: str | None) -> tuple[zenoh.CongestionControl, zenoh.Priority]:
    """(congestion control, priority) of ``service``'s publisher of ``key``.

    The control streams (state, setpoint, plan) and the diags are periodic: a service's loop
    publishes them with DROP, so that no slow or stopped consumer can block it, and the control
    streams at high priorities, which Zenoh sends on lanes of their own, ahead of everything else.
    Commands, pushes and run control are events that must arrive: BLOCK at the default priority.
    A tool (``service`` None: a test, a replay of a recording, the fault shim) has no loop to keep
    and wants every message delivered: BLOCK on every key. Zenoh keeps the order of the messages of
    one key whatever their priority."""
    parts = key.split("/")
    cc = zenoh.CongestionControl.DROP if service is not None else zenoh.CongestionControl.BLOCK
    if parts[-1] in PERIODIC:
        return cc, PERIODIC[parts[-1]]
    if len(parts) >= 2 and parts[-2] == "diag":
        return cc, zenoh.Priority.DATA_LOW
    return zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA


class PutMeter:
    """How long this node's puts take, in wall time (a put that waits for queue space shows here,
    and so does the wait for Python's GIL on the way back from Zenoh): :meth:`figures` gives
    ``put_ms_max`` since the previous call, ``puts`` and ``puts_slow`` (longer than
    :attr:`SLOW_S`) since the meter was made."""

    SLOW_S = 0.005

    def __init__(self):
        self._lock = threading.Lock()       # a node's puts may come from several threads
        self.n = 0
        self.slow = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        with self._lock:
            self.n += 1
            if seconds > self.max_s:
                self.max_s = seconds
            if seconds > self.SLOW_S:
                self.slow += 1

    def figures(self) -> dict:
        with self._lock:
            out = {"put_ms_max": self.max_s * 1e3, "puts": self.n, "puts_slow": self.slow}
            self.max_s = 0.0
        return out


class GcMeter:
    """Pauses of Python's garbage collector in this process (every thread stops for them).

    :meth:`figures`: ``gc_s`` (seconds in collections since the meter was installed),
    ``gc_collections``, and ``gc_max_ms``, the longest pause since the previous call. One meter per
    process (:meth:`installed`), fed by ``gc.callbacks``."""

    _the: "GcMeter | None" = None

    def __init__(self):
        self.total_s = 0.0
        self.count = 0
        self.max_s = 0.0
        self._t0 = 0.0
        gc.callbacks.append(self._on_gc)

    @classmethod
    def installed(cls) -> "GcMeter":
        if cls._the is None:
            cls._the = cls()
        return cls._the

    def _on_gc(self, phase: str, _info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        d = time.perf_counter() - self._t0
        self.total_s += d
        self.count += 1
        self.max_s = max(self.max_s, d)

    def figures(self) -> dict:
        m, self.max_s = self.max_s, 0.0
        return {"gc_s": self.total_s, "gc_collections": self.count, "gc_max_ms": m * 1e3}


class Node:
    """A Zenoh session of one service (or of a tool when ``service`` is None)."""

    def __init__(self, cfg: TransportConfig, service: str | None, remap=(), listen=()):
        """``listen``: endpoints a tool session listens on besides (tools listen nowhere by default,
        so other tools cannot reach them), e.g. ``["tcp/127.0.0.1:7460"]``."""
        zenoh.init_log_from_env_or("error")
        self.cfg = cfg
        self.service = service
        self.topics = Topics(cfg.namespace, cfg.robot)
        self.remap = parse_remap(remap, self.topics)
        self.zconfig = zenoh_config(cfg, service)      # kept for session_facts()
        if listen:
            self.zconfig.insert_json5("listen/endpoints", json.dumps(list(listen)))
        try:
            self.session = zenoh.open(self.zconfig)
        except Exception as e:  # zenoh.ZError: port in use, bad endpoint, ...
            raise WbmpcError(f"{service or 'tool'}: cannot open the Zenoh session: {e}") from None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list = []
        self._token = None
        self._seq: dict[str, int] = collections.defaultdict(int)
        self._closed = False
        self._facts: dict | None = None
        self.cpu = CpuMeter()
        self.puts = PutMeter()
        self.gc = GcMeter.installed()

    # -- publishing
    def publisher(self, key: str) -> zenoh.Publisher:
        """The session's publisher of ``key``, with the QoS of its kind (:func:`publisher_qos`)."""
        pub = self._pubs.get(key)
        if pub is None:
            cc, prio = publisher_qos(key, self.service)
            pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio, express=True)
            self._pubs[key] = pub
        return pub

    def next_seq(self, key: str) -> int:
        s = self._seq[key]
        self._seq[key] = s + 1
        return s

    def put(self, key: str, msg: Message) -> None:
        data = msg.encode()
        self.put_raw(key, data, crc_attachment(data))

    def put_raw(self, key: str, data: bytes, attachment: bytes | None = None) -> None:
        pub = self.publisher(key)
        t0 = time.perf_counter()
        pub.put(data, attachment=attachment)
        self.puts.add(time.perf_counter() - t0)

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
    def inbox(self, key: str, decoder: Callable[[bytes], Message], maxlen: int = 4096,
              ring: int | None = None) -> Inbox:
        """Decoded messages of ``key``. ``ring=N``: a :class:`RingInbox` (the newest N samples
        wait in Zenoh and are decoded when taken) for a stream drained once per tick."""
        if key in self.remap:
            log.info("subscribing to %s instead of %s (--remap)", self.remap[key], key)
            key = self.remap[key]
        if ring is not None:
            rbox = RingInbox(decoder, ring, name=key)
            sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(int(ring)))
            self._subs.append(sub)
            rbox.attach(sub)
            return rbox
        box = Inbox(decoder, maxlen, name=key)
        on_sample = box.push_sample
        # on Zenoh's Python callback thread (indirect): run on Zenoh's receiving thread itself,
        # the callback has to take the GIL from a thread Python does not know, per sample, and
        # waits for it while the node's own thread computes: measured here, that cost the
        # planner's and the interpolator's receiving threads ~0.15 core each in the walking stack
        self._subs.append(self.session.declare_subscriber(
            key, zenoh.handlers.Callback(on_sample, indirect=True)))
        return box

    def unsubscribe(self, box: RingInbox) -> None:
        """Undeclare the subscriber of a ring inbox (``inbox(..., ring=N)``): from here on Zenoh
        no longer delivers its key to this session; what waits in the ring is dropped."""
        sub = box.detach()
        if sub is None:
            return
        if sub in self._subs:
            self._subs.remove(sub)
        try:
            sub.undeclare()
        except Exception:  # zenoh.ZError: the session is closing
            pass

    def on_newest(self, key: str, decoder: Callable[[bytes], Message],
                  callback: Callable[[Message], None]) -> Inbox:
        """``callback(msg)`` for the newest message of ``key``, on a thread of this node's: the
        samples wait in a Zenoh ring of one (a sample that comes while the callback runs replaces
        the one waiting, inside Zenoh), and the thread blocks in Zenoh (without the GIL) until one
        is there. For a loop that each message drives and that must serve the newest when it falls
        behind: a callback slower than the stream skips messages instead of queueing them (one
        wake-up per message served; no Python queue). The thread ends when the node closes.
        The returned :class:`Inbox` only counts (``received``, ``bad``)."""
        if key in self.remap:
            log.info("subscribing to %s instead of %s (--remap)", self.remap[key], key)
            key = self.remap[key]
        box = Inbox(decoder, 1, name=key)
        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        self._subs.append(sub)

        def loop() -> None:
            while True:
                try:
                    s = sub.recv()
                except Exception:          # zenoh.ZError: undeclared, the node is closing
                    return
                box.push_sample(s)
                for msg in box.drain():
                    callback(msg)
        threading.Thread(target=loop, name=f"newest {key}", daemon=True).start()
        return box

    def subscribe_raw(self, key: str, callback: Callable[..., None], direct: bool = False,
                      attachment: bool = False) -> None:
        """``callback(key, payload)`` for every sample on ``key`` (``callback(key, payload,
        attachment)`` with ``attachment``: its bytes or None). By default on a Python thread of
        Zenoh's (a slow callback never holds up Zenoh's receiving); ``direct`` runs it on the
        receiving thread itself (for short callbacks that time arrivals)."""
        def on_sample(s):
            if attachment:
                att = s.attachment
                callback(str(s.key_expr), s.payload.to_bytes(), att.to_bytes() if att is not None else None)
            else:
                callback(str(s.key_expr), s.payload.to_bytes())
        self._subs.append(self.session.declare_subscriber(
            key, zenoh.handlers.Callback(on_sample, indirect=not direct)))

    # -- liveliness
    def announce(self) -> None:
        if self.service is None:
            raise WbmpcError("a tool session has no liveliness token")
        self._token = self.session.liveliness().declare_token(self.topics.alive(self.service))

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """``callback(service, alive)`` whenever a service's liveliness token appears (True) or
        disappears (False); tokens already alive are reported first (history)."""
        def on_sample(s):
            callback(str(s.key_expr).rsplit("/", 1)[-1], s.kind == zenoh.SampleKind.PUT)
        self._subs.append(self.session.liveliness().declare_subscriber(
            self.topics.alive_all, on_sample, history=True))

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
        """Publish ``values`` on diag/<service>, with the process's CPU use (:class:`CpuMeter`:
        ``cpu_cores`` since the previous diag, ``cpu_s``, ``cpu_wall_s``) and, for services, its
        garbage-collector pauses (:class:`GcMeter`: ``gc_s``, ``gc_collections``, ``gc_max_ms``) and the
        session's Zenoh facts (listen and connect endpoints, scouting, ACL, user), so a running
        stack can be audited."""
        key = self.topics.diag(self.service or "tool")
        values = {**values, **self.cpu.figures(), **self.puts.figures()}
        if self.service is not None:
            values.update(self.gc.figures())
            if self._facts is None:
                self._facts = session_facts(self)
            values = {**values, **self._facts}
        self.put(key, Diag(seq=self.next_seq(key), t_ns=t_ns, service=self.service or "tool",
                           values=values))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:       # stop receiving before the session goes: no data for undeclared keys
            try:
                sub.undeclare()
            except Exception:  # already gone with a closed session
                pass
        self._subs.clear()
        try:
            self.session.close()
        except Exception:  # closing twice or after an interpreter shutdown
            pass
