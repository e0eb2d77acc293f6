"""Fault injection and the receivers' guards, without processes (shared/faults.py, shared/ordering.py,
Inbox CRC)."""
import numpy as np
import pytest

from shared.errors import WbmpcError
from shared.faults import FaultInjector, FaultSpec
from shared.ordering import NEW, OLD, RESET, ClockWatch, order_key
from shared.messages import State
from shared.robot.layout import NQ, NV
from shared.topics import Topics
from shared.transport import Inbox, crc_attachment, parse_remap


def feed_all(inj, n=400, size=64):
    out = []
    for i in range(n):
        out += inj.feed(bytes([i % 256]) * size, i * 1e-3, i)
    return out + inj.expired(1e9)


def test_no_faults_is_the_identity():
    out = feed_all(FaultInjector(FaultSpec(), seed=1))
    assert [m for _, _, m in out] == list(range(400))
    assert all(d == bytes([m % 256]) * 64 for _, d, m in out)


def test_each_fault_alone_does_what_it_says():
    c = FaultInjector(FaultSpec(drop=1.0))
    assert feed_all(c) == [] and c.counts["dropped"] == 400
    out = feed_all(FaultInjector(FaultSpec(duplicate=1.0)))
    assert [m for _, _, m in out] == [i for i in range(400) for _ in range(2)]
    out = feed_all(FaultInjector(FaultSpec(truncate=1.0)))
    assert all(len(d) < 64 for _, d, _ in out)
    out = feed_all(FaultInjector(FaultSpec(flip=1.0)))
    for _, d, m in out:
        diff = np.unpackbits(np.frombuffer(d, np.uint8) ^ np.uint8(m % 256))
        assert diff.sum() == 1
    out = feed_all(FaultInjector(FaultSpec(reorder=1.0)))       # pairs swap
    assert [m for _, _, m in out][:6] == [1, 0, 3, 2, 5, 4]
    out = feed_all(FaultInjector(FaultSpec(delay=0.25)))
    assert all(abs(t - m * 1e-3 - 0.25) < 1e-12 for t, _, m in out)
    out = feed_all(FaultInjector(FaultSpec(drop=1.0, skip=10)))
    assert [m for _, _, m in out] == list(range(10))


def test_faults_are_seeded_and_counted():
    spec = FaultSpec(drop=0.1, duplicate=0.2, reorder=0.2, truncate=0.05, flip=0.05)
    a, b, c = (FaultInjector(spec, seed=s) for s in (7, 7, 8))
    oa, ob, oc = feed_all(a), feed_all(b), feed_all(c)
    assert oa == ob and oa != oc
    n = a.counts
    assert n["sent"] == len(oa) == n["received"] - n["dropped"] + n["duplicated"]
    assert sum(d != bytes([m % 256]) * 64 for _, d, m in oa) == n["truncated"] + n["flipped"]
    with pytest.raises(ValueError):
        FaultSpec(drop=1.5)


def test_a_held_copy_is_released_after_hold_s():
    inj = FaultInjector(FaultSpec(reorder=1.0, hold_s=0.02))
    assert inj.feed(b"x", 0.0) == [] and inj.expired(0.01) == []
    assert inj.expired(0.03) == [(0.0, b"x", None)]


def test_clock_watch_tells_late_messages_from_a_restarted_clock():
    w = ClockWatch(run=5)
    assert [w.see(t) for t in (1, 2, 3, 5, 4, 6, 6, 7)] == [NEW] * 4 + [OLD, NEW, OLD, NEW]
    assert w.resets == 0
    kinds = [w.see(t) for t in (0, 0, 1, 2, 3)]            # motor_sim restarted: its clock is at 0
    assert kinds == [RESET, OLD, NEW, NEW, NEW] and w.resets == 1 and w.newest == 3
    w = ClockWatch(run=5)
    for t in range(10, 20):
        w.see(t)
    kinds = [w.see(t) for t in (1, 2, 3, 4, 5, 6, 7)]            # a clock that went back, not to 0
    assert kinds == [OLD] * 4 + [RESET, NEW, NEW] and w.resets == 1 and w.newest == 7
    w = ClockWatch(run=3)
    for t in (10, 11, 12):
        w.see(t)
    assert [w.see(t) for t in (5, 12, 6, 13, 5, 5, 5)] == [OLD, OLD, OLD, NEW, OLD, OLD, OLD]
    assert w.resets == 0                           # no increasing run below the newest time


def test_order_key_puts_time_before_seq():
    class M:
        def __init__(self, t, s):
            self.t_ns, self.seq = t, s
    assert order_key(M(2, 0)) > order_key(M(1, 99))        # a restarted publisher (seq 0) is newer
    assert order_key(M(2, 5)) == order_key(M(2, 5))


def test_inbox_drops_a_payload_whose_crc_does_not_match():
    q = np.zeros(NQ)
    q[3] = 1.0
    data = State(seq=0, t_ns=0, q=q, v=np.zeros(NV), fell=False).encode()
    crc = int.from_bytes(crc_attachment(data), "little")
    box = Inbox(State.decode)
    box.push_bytes(data, crc)
    box.push_bytes(data)                              # no CRC: validated by decoding only
    flipped = bytearray(data)
    flipped[-20] ^= 0x01                              # inside a float: still decodes
    State.decode(bytes(flipped))
    box.push_bytes(bytes(flipped), crc)
    box.push_bytes(data[:-3], crc)
    assert (box.received, box.bad) == (2, 2)


def test_remap_names_are_stack_keys():
    t = Topics("wbmpc", "humanoid")
    assert parse_remap(["plan=faults/humanoid/plan"], t) == {"wbmpc/humanoid/plan": "faults/humanoid/plan"}
    with pytest.raises(WbmpcError):
        parse_remap(["plan"], t)


def test_clockwatch_newest_usable_picks_the_newest_usable_and_counts_the_rest():
    from types import SimpleNamespace as M
    w = ClockWatch(run=3)
    resets = []
    out, n_old, n_skip = w.newest_usable([M(t_ns=t) for t in (10, 20, 15, 30)], resets.append)
    assert out.t_ns == 30 and n_old == 1 and n_skip == 2 and resets == []
    out, n_old, n_skip = w.newest_usable([M(t_ns=t) for t in (30, 5)], resets.append)
    assert out is None and n_old == 2 and n_skip == 0
    out, n_old, n_skip = w.newest_usable([M(t_ns=0), M(t_ns=1)], resets.append)      # t = 0: a restarted clock
    assert [r.t_ns for r in resets] == [0] and out.t_ns == 1 and n_old == 0 and n_skip == 1
