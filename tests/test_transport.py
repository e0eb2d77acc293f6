"""Transport shell: the Inbox's blocking get / wake-up over real Zenoh on loopback, the CPU meter
every diag carries."""
import dataclasses
import threading
import time

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.messages import Diag, State
from shared.transport import CpuMeter, GcMeter, Inbox, Node


def _state(seq: int) -> State:
    q = np.zeros(25)
    q[3] = 1.0
    return State(seq=seq, t_ns=seq * 1_000_000, q=q, v=np.zeros(24), fell=False)


@pytest.fixture
def pair(base_port):
    cfg = load_stack_config()
    tc = dataclasses.replace(cfg.transport, base_port=base_port)
    a, b = Node(tc, "motor_sim"), Node(tc, "interpolator")
    yield a, b
    a.close()
    b.close()


def test_inbox_get_times_out_empty_and_returns_in_order():
    box = Inbox(State.decode)
    t0 = time.monotonic()
    assert box.get(timeout=0.05) is None
    assert time.monotonic() - t0 >= 0.05
    for i in range(3):
        box.push_bytes(_state(i).encode())
    assert [box.get(timeout=0).seq for _ in range(3)] == [0, 1, 2]
    assert box.get(timeout=0) is None


def test_inbox_wakes_a_blocked_consumer_for_every_message():
    """A consumer blocked in get() is woken by each push (no lost wake-up), from another thread."""
    box = Inbox(State.decode)
    data = [_state(i).encode() for i in range(300)]
    got = []

    def consume():
        while len(got) < len(data):
            m = box.get(timeout=2.0)
            if m is None:
                return
            got.append(m.seq)

    th = threading.Thread(target=consume)
    th.start()
    for i, d in enumerate(data):
        box.push_bytes(d)
        if i % 3 == 0:
            time.sleep(0.0005)       # let the consumer block again between some pushes
    th.join(10)
    assert got == list(range(300)) and box.received == 300


def test_inbox_overflow_drops_oldest_and_counts():
    box = Inbox(State.decode, maxlen=4)
    for i in range(6):
        box.push_bytes(_state(i).encode())
    assert box.overflow == 2 and [m.seq for m in box.drain()] == [2, 3, 4, 5]


def test_inbox_over_zenoh_counts_bad_crc(pair):
    a, b = pair
    box = b.inbox(a.topics.state, State.decode)
    assert a.wait_matching(a.topics.state, 10)
    time.sleep(0.2)
    a.put(a.topics.state, _state(1))
    data = _state(2).encode()
    a.put_raw(a.topics.state, data, attachment=(123).to_bytes(4, "little"))   # wrong CRC
    m = box.get(timeout=5.0)
    assert m is not None and m.seq == 1
    deadline = time.monotonic() + 5
    while box.bad < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert box.bad == 1 and box.received == 1


def test_cpu_meter_counts_this_process_cpu_time():
    meter = CpuMeter()
    t0 = time.process_time()
    while time.process_time() - t0 < 0.2:        # burn 0.2 s of CPU
        sum(range(1000))
    f = meter.figures()
    assert f["cpu_s"] >= 0.19 and f["cpu_cores"] > 0.0
    assert f["cpu_cores"] == pytest.approx(f["cpu_s"] / f["cpu_wall_s"])     # first: since made
    time.sleep(0.1)
    g = meter.figures()                           # then: over the interval since the last call
    assert g["cpu_s"] >= f["cpu_s"] and g["cpu_wall_s"] >= f["cpu_wall_s"] + 0.1
    assert g["cpu_cores"] == pytest.approx((g["cpu_s"] - f["cpu_s"]) / (g["cpu_wall_s"] - f["cpu_wall_s"]),
                                           rel=1e-3, abs=1e-3)


def test_every_diag_carries_the_cpu_figures(pair):
    a, b = pair
    diags = b.inbox(a.topics.diag("motor_sim"), Diag.decode)
    assert a.wait_matching(a.topics.diag("motor_sim"), 10)
    time.sleep(0.2)
    a.publish_diag(0, {"x": 1})
    t0 = time.process_time()
    while time.process_time() - t0 < 0.2:
        sum(range(1000))
    a.publish_diag(0, {"x": 2})
    d1, d2 = diags.get(timeout=5.0), diags.get(timeout=5.0)
    assert d1 is not None and d2 is not None
    for d in (d1, d2):
        assert {"cpu_cores", "cpu_s", "cpu_wall_s", "gc_s", "gc_collections", "gc_max_ms"} <= set(d.values)
    v1, v2 = d1.values, d2.values
    assert v2["cpu_s"] - v1["cpu_s"] >= 0.19          # the CPU burnt between the two diags
    assert v2["cpu_cores"] == pytest.approx((v2["cpu_s"] - v1["cpu_s"]) / (v2["cpu_wall_s"] - v1["cpu_wall_s"]),
                                            rel=1e-3, abs=1e-3)


def test_ring_inbox_keeps_the_newest_and_checks_them_when_taken(pair):
    """ring=N: samples wait in Zenoh's ring (no Python callback); drain() decodes the newest N in
    order; a bad CRC among them is counted when taken; get() polls with a timeout."""
    a, b = pair
    box = b.inbox(a.topics.state, State.decode, ring=4)
    assert a.wait_matching(a.topics.state, 10)
    time.sleep(0.2)
    assert box.get(timeout=0.05) is None
    for i in range(10):
        a.put(a.topics.state, _state(i))
    a.put_raw(a.topics.state, _state(10).encode(), attachment=(7).to_bytes(4, "little"))   # bad CRC
    deadline = time.monotonic() + 5
    got = []
    while time.monotonic() < deadline and box.bad == 0:     # until the last (bad) one is taken
        got += [m.seq for m in box.drain()]
        time.sleep(0.05)
    assert got == sorted(got) and got[-1] == 9 and len(got) <= 10
    assert box.bad == 1 and box.received == len(got) and box.overflow == 0
    a.put(a.topics.state, _state(11))
    m = box.get(timeout=5.0)
    assert m is not None and m.seq == 11


def test_unsubscribe_stops_the_delivery_of_a_ring_inbox(pair):
    """Node.unsubscribe(box): the publisher no longer has a matching subscriber (Zenoh stops
    sending the key to that session), nothing more reaches the box, the node no longer keeps the
    subscriber; a second unsubscribe is harmless."""
    a, b = pair
    box = b.inbox(a.topics.state, State.decode, ring=2)
    assert a.wait_matching(a.topics.state, 10)
    a.put(a.topics.state, _state(1))
    m = box.get(timeout=5.0)
    assert m is not None and m.seq == 1
    n_subs = len(b._subs)
    b.unsubscribe(box)
    assert len(b._subs) == n_subs - 1
    pub = a.publisher(a.topics.state)
    deadline = time.monotonic() + 10
    while pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not pub.matching_status.matching
    a.put(a.topics.state, _state(2))
    assert box.get(timeout=0.3) is None and box.received == 1
    b.unsubscribe(box)


def test_on_newest_serves_the_newest_and_skips_what_came_while_busy(pair):
    """on_newest: a callback slower than the stream is handed the newest message each time (the
    ones that came while it ran are replaced in Zenoh, not queued), the last one always; a bad CRC
    is counted; after close() the thread has ended."""
    a, b = pair
    got, done = [], threading.Event()

    def slow(msg):
        got.append(msg.seq)
        if msg.seq == 39:
            done.set()
        time.sleep(0.03)                         # busy: ~6 messages come meanwhile

    box = b.on_newest(a.topics.state, State.decode, slow)
    assert a.wait_matching(a.topics.state, 10)
    time.sleep(0.2)
    for i in range(40):
        a.put(a.topics.state, _state(i))
        time.sleep(0.005)
    assert done.wait(10), got
    assert got == sorted(got) and got[-1] == 39 and len(got) < 20     # skipped, in order, the last served
    a.put_raw(a.topics.state, _state(40).encode(), attachment=(7).to_bytes(4, "little"))   # bad CRC
    deadline = time.monotonic() + 5
    while box.bad == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert box.bad == 1 and box.received == len(got) and got[-1] == 39
    names = lambda: [t.name for t in threading.enumerate() if t.name.startswith("newest ")]
    assert names()
    b.close()
    deadline = time.monotonic() + 5
    while names() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not names()


def test_gc_meter_times_collections_and_freeze_moves_the_set_up_out_of_them():
    import gc
    from shared.service import freeze_gc
    meter = GcMeter.installed()
    assert GcMeter.installed() is meter
    junk = [[i] for i in range(200_000)]            # a set-up's worth of objects
    before = meter.figures()
    t0 = time.perf_counter()
    gc.collect()
    took = time.perf_counter() - t0
    f = meter.figures()
    assert f["gc_collections"] >= before["gc_collections"] + 1
    assert 0 < f["gc_s"] - before["gc_s"] <= took + 1e-3 and 0 < f["gc_max_ms"] <= took * 1e3 + 1
    assert meter.figures()["gc_max_ms"] == 0.0         # the longest since the previous call
    try:
        assert freeze_gc() >= len(junk) and gc.get_freeze_count() >= len(junk)
        t0 = time.perf_counter()
        gc.collect()                                  # the frozen objects are not walked
        frozen = time.perf_counter() - t0
        assert frozen < took, (frozen, took)
    finally:
        gc.unfreeze()
    del junk


_STALLED_READER = """
import sys, time, dataclasses
from shared.config import load_stack_config
from shared.transport import Node
cfg = load_stack_config()
node = Node(dataclasses.replace(cfg.transport, base_port=int(sys.argv[1])), "recorder")
state = {"stalled": False}
def on_sample(_k, _d):
    if not state["stalled"]:
        state["stalled"] = True
        time.sleep(3.0)                      # on Zenoh's receiving thread (direct): it reads nothing
for key in sys.argv[2:]:
    node.subscribe_raw(key, on_sample, direct=True)
print("ready", flush=True)
time.sleep(30.0)
"""


def test_a_stalled_consumer_never_blocks_a_periodic_stream_but_does_block_an_event_stream(base_port, procs):
    """A subscriber process stops reading for 3 s. The plan stream (periodic, DROP) goes on: its
    puts stay short and another subscriber keeps receiving; a command stream (events that must
    arrive, BLOCK) waits for the stalled reader: its puts block for most of the stall. Payloads are
    large (100 kB at ~1 kHz) so that the stalled reader's buffers fill within the stall."""
    import subprocess
    import sys

    import zenoh

    from shared.config import REPO_ROOT
    from shared.transport import publisher_qos

    cfg = load_stack_config()
    tc = dataclasses.replace(cfg.transport, base_port=base_port)
    pub, normal = Node(tc, "planner"), Node(tc, "interpolator")
    t = pub.topics
    assert publisher_qos(t.plan, "planner")[0] == zenoh.CongestionControl.DROP
    assert publisher_qos(t.cmd_velocity, "commander")[0] == zenoh.CongestionControl.BLOCK
    assert publisher_qos(t.plan, None)[0] == zenoh.CongestionControl.BLOCK     # a tool: everything
    try:
        out = {}
        for key in (t.plan, t.cmd_velocity):
            reader = procs.start([sys.executable, "-c", _STALLED_READER, str(base_port), key], cwd=REPO_ROOT,
                                 stdout=subprocess.PIPE, text=True)
            assert reader.stdout.readline().strip() == "ready"
            arrivals: list[float] = []
            normal.subscribe_raw(key, lambda _k, _d: arrivals.append(time.monotonic()), direct=True)
            time.sleep(1.5)                          # both subscriptions known to the publisher
            data = b"x" * 100_000
            worst, t_end = 0.0, time.monotonic() + 2.5
            while time.monotonic() < t_end:
                t0 = time.monotonic()
                pub.put_raw(key, data)
                worst = max(worst, time.monotonic() - t0)
                time.sleep(0.001)
            a = np.array(arrivals)
            a = a[a < t_end]
            out[key] = (worst, float(np.diff(a).max()) if len(a) > 1 else float("inf"), len(a))
            reader.kill()
            reader.wait(10)
        worst, gap, n = out[t.plan]
        assert worst < 1.0 and gap < 1.0 and n > 100, out
        worst, gap, n = out[t.cmd_velocity]
        assert worst > 1.5, out                      # the same stall does hold up a BLOCK publisher
    finally:
        pub.close()
        normal.close()


def test_put_meter_reports_the_longest_put_and_slow_puts_in_the_diag(pair):
    a, b = pair
    diags = b.inbox(a.topics.diag("motor_sim"), Diag.decode)
    assert a.wait_matching(a.topics.diag("motor_sim"), 10)
    a.puts.add(0.012)
    a.puts.add(0.001)
    a.publish_diag(0, {})
    d = diags.get(timeout=5.0)
    assert d is not None
    assert d.values["put_ms_max"] == pytest.approx(12.0)
    assert d.values["puts_slow"] == 1 and d.values["puts"] == 2
    a.publish_diag(0, {})                            # the maximum is per diag period; the counts are not
    d = diags.get(timeout=5.0)
    assert d.values["put_ms_max"] < 5.0 and d.values["puts"] == 3


def test_publisher_qos_drops_only_a_services_periodic_streams():
    import zenoh

    from shared.topics import Topics
    from shared.transport import publisher_qos

    t = Topics()
    D, B, P = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK, zenoh.Priority
    assert publisher_qos(t.state, "motor_sim") == (D, P.REAL_TIME)
    assert publisher_qos(t.setpoint, "interpolator") == (D, P.REAL_TIME)
    assert publisher_qos(t.plan, "planner") == (D, P.INTERACTIVE_HIGH)
    assert publisher_qos(t.diag("recorder"), "recorder") == (D, P.DATA_LOW)
    for key in (t.cmd_velocity, t.cmd_push, t.control):
        assert publisher_qos(key, "commander") == (B, P.DATA), key
    assert publisher_qos("faults/humanoid/plan", None) == (B, P.INTERACTIVE_HIGH)   # the fault shim: a tool
    assert publisher_qos(t.state, None) == (B, P.REAL_TIME)
