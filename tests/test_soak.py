"""A short soak: the supervised stack in real time for about 100 s at the default recording level.

It runs `wbmpc bench soak`'s own code (the robot standing and pushed, sampled every 5 s) with
short segments and a small cap on disk, and checks the recorder's memory stays flat (slope far
below the 0.55 MB/s it grew at before it was bounded), the recording rate of the default level,
that segments rotate, the oldest are deleted, every one left is a complete .rrd, and nothing
restarted. Figures of the run go to the test's output (-s) through the bench's own lines.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import rerun.chunk as rrc

from conftest import free_base_port
from test_recorder import read_rrd
from wbmpc.bench_soak import slope_per_h
from wbmpc.cli import main
from wbmpc.stack import SERVICES

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

DURATION_S = 100.0
KEEP_MB = 1.0
#: 15 s segments (two rotations even at a real-time factor of 0.4: 30 s segments rotated once in
#: runs at 0.59-0.72 here, the machine shared) of ~0.8 MB, so the cap deletes one by the second
SETS = ("recorder.segment_s=15", "recorder.light.flush_s=10", f"recorder.keep_mb={KEEP_MB:g}")
#: the recorder's RSS slope over the samples from STEADY_S on (the start-up excluded): it grew
#: 0.55 MB/s before it was bounded. Measured here (the machine shared, real-time factor 0.5-0.7):
#: 0.040-0.154 MB/s, steps of +-4-6 MB between two samples included, which is as much as a run
#: this short can resolve; the bound is the regression to catch, not the hour's figure
MAX_SLOPE_MB_PER_S = 0.2
STEADY_S = 40.0


def test_short_soak_recorder_memory_is_flat_and_segments_rotate_readable(tmp_path, capsys):
    out = tmp_path / "soak.json"
    argv = ["bench", "soak", "--duration", str(DURATION_S), "--period", "5", "--loop", "stand",
            "--base-port", str(free_base_port()), "--json", str(out)]
    for s in SETS:
        argv += ["--set", s]
    assert main(argv) == 0
    print(capsys.readouterr().out)
    r = json.loads(out.read_text())
    for key in ("duration_s", "fell", "rss_slope_mb_per_h", "recording_mb_per_s", "restarts"):
        assert key in r, key
    assert set(r["rss_slope_mb_per_h"]) == set(SERVICES) == set(r["restarts"])
    try:
        import matplotlib  # noqa: F401
        assert out.with_suffix(".png").stat().st_size > 0
    except ImportError:
        pass
    rows = [x for x in r["sample_rows"] if x["t_s"] >= STEADY_S]
    t_s = [x["t_s"] for x in rows]
    rss = [x["services"]["recorder"]["rss_mb"] for x in rows]
    slope = slope_per_h(t_s, rss) / 3600.0
    print(f"recorder RSS slope {slope:.4f} MB/s from {STEADY_S:.0f} s ({rss[0]} -> {rss[-1]} MB), "
          f"recording {r['recording_mb_per_s']} MB/s, CPU {r['cpu_cores_median']['recorder']}")
    assert r["samples"] >= 15 and r["duration_s"] >= DURATION_S - 1
    assert len(rows) >= 10 and None not in rss, rss
    assert slope < MAX_SLOPE_MB_PER_S, rss                         # it was 0.55 MB/s
    assert r["restarts"] == {s: 0 for s in SERVICES}
    run_dir = Path(r["run_dir"])
    log = (run_dir / "logs" / "recorder.log").read_text()
    rotations = len(re.findall(r"recording: closed segment", log))
    # <= 0.1 MB per second of stack time at the light level, once the static data every segment
    # starts with (the blueprint, ~0.5 MB) is set apart: 15 s segments here repeat it every 15 s,
    # the default 600 s ones every 10 minutes
    sims = [x["sim_t_s"] for x in r["sample_rows"] if x.get("sim_t_s") is not None]
    static_mb = _static_mb(tmp_path)
    data_rate = r["recording_mb_per_s"] - rotations * static_mb / max(sims[-1] - sims[0], 1e-9)
    print(f"static data per segment {static_mb:.3f} MB, {rotations} rotations: {data_rate:.4f} MB/s of data")
    assert r["recording_mb_per_s"] is not None and data_rate <= 0.1
    deleted = len(re.findall(r"recording: deleted the oldest segment", log))
    assert rotations >= 2 and deleted >= 1, log[-2000:]
    files = sorted(run_dir.glob("recording*.rrd"))
    assert not (run_dir / "recording.rrd").exists()               # the first segment went first
    assert len(files) == rotations + 1 - deleted
    assert sum(f.stat().st_size for f in files[:-1]) <= KEEP_MB * 1e6
    t_last = 0
    for f in files:
        assert len(rrc.RrdReader(f).store()) > 0                  # each closed with its footer
        t = read_rrd(f)["/state/base_height"]["t"]
        assert t and t[0] > t_last                                # consecutive stretches of time
        t_last = t[-1]


def _static_mb(tmp_path) -> float:
    """Size of a segment with nothing but what every segment starts with (the blueprint) [MB]."""
    from services.recorder.writer import open_recording
    f = tmp_path / "static.rrd"
    rec = open_recording(rrd=f)
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    return f.stat().st_size / 1e6
