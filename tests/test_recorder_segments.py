"""Recorder policy and segments: decimation by key before decoding, rotation and the cap on disk.

The segments are real .rrd files written by the Rerun SDK and read back with
``rerun.chunk.RrdReader`` (``store()`` needs the footer each closed segment must have).
"""
from __future__ import annotations

import dataclasses
import logging

import pytest
import rerun.chunk as rrc

from services.recorder.core import MessageQueue, Recorder
from services.recorder.policy import Decimator, KeyKinds, SegmentPolicy, level_of
from services.recorder.segments import SegmentedRecording, segment_path
from services.recorder.writer import RecordingWriter
from shared.config import ConfigError, RecordLevel, load_stack_config
from shared.topics import Topics
from test_recorder import make_plan, make_setpoint, read_rrd, standing_states

CFG = load_stack_config()
T = Topics()
LEVEL = RecordLevel(state_every=4, pose_every=2, setpoint_every=10, plan_every=3, diag_every=2,
                    trajectory_log_s=0.1, flush_s=1.0)


def test_key_kinds_and_decimation_per_key():
    kinds = KeyKinds(T)
    assert [kinds(k) for k in (T.state, T.plan, T.setpoint, T.cmd_velocity, T.cmd_push, T.control,
                               T.diag("planner"), "other/key")] == \
        ["state", "plan", "setpoint", "cmd_velocity", "cmd_push", "control", "diag", "other"]
    d = Decimator(LEVEL, T)
    states = [d.keep(T.state) for _ in range(10)]
    assert [i for i, k in enumerate(states) if k] == [0, 4, 8]
    assert [i for i in range(7) if d.keep(T.plan)] == [0, 3, 6]
    # diag is decimated per service: two services, each keeps its own first of every two
    got = [(s, d.keep(T.diag(s))) for _ in range(3) for s in ("planner", "motor_sim")]
    assert [s for s, k in got if k] == ["planner", "motor_sim", "planner", "motor_sim"]
    assert all(d.keep(T.cmd_velocity) for _ in range(5)) and all(d.keep(T.cmd_push) for _ in range(5))
    assert d.offered["state"] == 10 and d.kept["state"] == 3 and d.kept["cmd_velocity"] == 5


def test_states_every_few_ticks_keep_the_levels_rates_in_plant_ticks():
    # LEVEL: a state every 4 ticks, a pose every 2 logged states (8 ticks); states every 2 ticks
    d = Decimator(LEVEL, T, state_every_ticks=2)
    assert d.every("state") == 2 and [i for i in range(6) if d.keep(T.state)] == [0, 2, 4]
    assert Decimator(LEVEL, T, state_every_ticks=5).every("state") == 1       # never below one


def test_level_off_and_range_checks():
    off = load_stack_config(sets=("recorder.level=off",))
    assert level_of(off.recorder) is None
    assert level_of(CFG.recorder) == CFG.recorder.light            # the default is light
    with pytest.raises(ConfigError, match=r"recorder.light.state_every: 0 is out of range; valid range \[1, inf\)"):
        load_stack_config(sets=("recorder.light.state_every=0",))
    with pytest.raises(ConfigError, match=r"recorder.keep_mb: -1.0 is out of range"):
        load_stack_config(sets=("recorder.keep_mb=-1",))
    with pytest.raises(ConfigError, match="off"):
        RecordingWriter(None, off.recorder)


def test_skipped_messages_are_never_decoded(tmp_path):
    """Undecodable bytes on the state key: only the kept ones are decoded (and counted bad)."""
    cfg = dataclasses.replace(CFG.recorder, light=LEVEL)
    writer = RecordingWriter(SegmentedRecording(tmp_path / "r.rrd", SegmentPolicy()).rec, cfg)
    rec = Recorder(writer, 1000)
    for _ in range(40):
        rec.offer(T.state, b"\x81\xa1vx")          # truncated msgpack
    while rec.step():
        pass
    c = rec.counters()
    assert (c["received"], c["skipped"], c["kept_state"], c["bad_dropped"]) == (40, 30, 10, 10)
    writer.close()


def test_queue_keeps_the_newest_skipped_state_for_the_end():
    q = MessageQueue(100, Decimator(LEVEL, T))
    for i in range(6):
        q.push(T.state, bytes([i]))
    assert q.bytes == 2
    assert [d for _, d in q.pop_many(10)] == [bytes([0]), bytes([4])]
    assert q.bytes == 0
    assert q.last_skipped_state == (T.state, bytes([5]))
    q.push(T.state, bytes([6]))
    q.push(T.state, bytes([7]))                     # skipped: 6; 8 would be kept
    q.push(T.state, bytes([8]))
    assert q.last_skipped_state is None


def test_segment_policy():
    p = SegmentPolicy(segment_ns=10_000_000_000, segment_bytes=1000, keep_bytes=2500)
    assert not p.rotate(None, 5, 10_000)                     # no data yet
    assert not p.rotate(0, 9_999_999_999, 999)
    assert p.rotate(0, 10_000_000_000, 0)                    # by time
    assert p.rotate(0, 1, 1000)                              # by size
    assert not p.rotate(5_000_000_000, 1_000_000, 999)       # the clock restarted
    assert p.to_delete([1000, 1000, 1000, 10]) == 1          # 3010 > 2500: the oldest goes
    assert p.to_delete([1000, 1000, 1000, 600]) == 2         # 3600 -> 2600 > 2500 -> 1600
    assert p.to_delete([5000]) == 0                          # never the open segment
    assert SegmentPolicy().to_delete([10 ** 12] * 5) == 0    # no cap
    assert not SegmentPolicy().rotate(0, 10 ** 15, 10 ** 12)


def test_segments_rotate_by_stack_time_stay_readable_and_the_oldest_are_deleted(tmp_path, caplog):
    cfg = dataclasses.replace(CFG.recorder, level="full", segment_s=0.2, segment_mb=0.0, keep_mb=0.0)
    policy = SegmentPolicy.from_config(cfg)
    path = tmp_path / "recording.rrd"
    seg = SegmentedRecording(path, policy, recording_id="soak")
    writer = RecordingWriter(seg.rec, cfg)
    rec = Recorder(writer, 100_000, seg)
    states = standing_states(1000)                            # 1 s of stack time
    caplog.set_level(logging.INFO, logger="recorder")
    for i, s in enumerate(states):
        rec.offer(T.state, s.encode())
        rec.offer(T.setpoint, make_setpoint(s, i).encode())
        if i % 10 == 0:
            rec.offer(T.plan, make_plan(s, seq=i // 10).encode())
        if i % 50 == 49:                                      # the node flushes on a timer
            while rec.step():
                pass
            rec.flush()
    assert rec.finish()
    c = rec.counters()
    assert c["rotations"] >= 4 and c["segments"] == c["rotations"] + 1
    assert [p.name for p in seg.files] == ["recording.rrd"] + [f"recording.{i:04d}.rrd"
                                                               for i in range(1, c["rotations"] + 1)]
    t_all = []
    for f in seg.files:
        assert len(rrc.RrdReader(f).store()) > 0              # footer: closed properly
        ents = read_rrd(f)
        geoms = [e for e, v in ents.items() if e.count("/") == 3 and e.startswith("/robot/")
                 and not e.endswith("trajectory")]
        assert geoms and all(ents[e]["static"] for e in geoms)     # the model in every segment
        t = ents["/state/base_height"]["t"]
        t_all += t
        assert t[-1] - t[0] <= policy.segment_ns + 50_000_000      # about one segment of time
    assert sorted(t_all) == [s.t_ns for s in states]                 # every state, in one segment each
    assert sum("closed segment" in r.message for r in caplog.records) == c["rotations"]

    # a cap: the oldest go first, the total stays under it, and each deletion is logged
    sizes = [f.stat().st_size for f in seg.files]
    cap = sum(sizes[-3:]) + 1
    cfg2 = dataclasses.replace(cfg, keep_mb=cap / 1e6)
    seg2 = SegmentedRecording(tmp_path / "capped.rrd", SegmentPolicy.from_config(cfg2))
    rec2 = Recorder(RecordingWriter(seg2.rec, cfg2), 100_000, seg2)
    caplog.clear()
    for i, s in enumerate(states):
        rec2.offer(T.state, s.encode())
        if i % 10 == 0:
            rec2.offer(T.plan, make_plan(s, seq=i // 10).encode())
        if i % 50 == 49:
            while rec2.step():
                pass
            rec2.flush()
            assert sum(f.stat().st_size for f in seg2.files[:-1]) <= cap
    rec2.finish()
    c2 = rec2.counters()
    assert c2["segments_deleted"] >= 1 and c2["rrd_bytes_deleted"] > 0
    assert not (tmp_path / "capped.rrd").exists()                    # the first went first
    assert segment_path(tmp_path / "capped.rrd", c2["segment_index"]).exists()
    assert sum("deleted the oldest segment" in r.message for r in caplog.records) == c2["segments_deleted"]
    for f in seg2.files:
        assert len(rrc.RrdReader(f).store()) > 0


def test_rotation_frees_the_closed_segments_stream(tmp_path):
    """A closed segment's recording stream (its batcher and file-sink threads, buffers, footer
    manifest) is freed at the rotation: Rerun's bindings keep every stream until told to drop the
    orphans. Counted by the process's threads: each stream has two; the blueprint stream each
    segment's send_blueprint makes still keeps two (a Rerun memory sink, left as it is)."""
    import os
    seg = SegmentedRecording(tmp_path / "r.rrd", SegmentPolicy())
    writer = RecordingWriter(seg.rec, CFG.recorder)
    n0 = len(os.listdir("/proc/self/task"))
    rotations = 5
    for _ in range(rotations):
        seg.rotate(writer)
    grown = len(os.listdir("/proc/self/task")) - n0
    writer.close()
    assert grown <= 2 * rotations + 2, grown       # 4 per rotation when the old streams were kept
    assert all(len(rrc.RrdReader(f).store()) > 0 for f in seg.files[:-1])
