"""The soak benchmark's figures from samples (pure; the run itself is tests/test_soak.py)."""
import pytest

from wbmpc.bench_soak import cpu_s, overrun_bursts, rss_mb, slope_per_h, summarize
from wbmpc.stack import SERVICES


def sample(t, rss, pid=100, up=True, sim=None, rec=0, overruns=0):
    return {"t_s": t, "sim_t_s": t if sim is None else sim, "up": up, "recording_bytes": rec,
            "recording_disk_bytes": rec, "recording_files": 1,
            "services": {s: {"pid": pid if s != "planner" else 7, "rss_mb": rss, "cpu_cores": 0.1,
                             "overruns": overruns} for s in SERVICES}}


def test_slope_is_least_squares_per_hour():
    assert slope_per_h([0, 10, 20], [5.0, 6.0, 7.0]) == pytest.approx(360.0)
    assert slope_per_h([0, 10, 20], [5.0, None, 7.0]) == pytest.approx(360.0)   # a missing sample
    assert slope_per_h([0], [1.0]) == 0.0


def test_summary_of_a_soak_with_a_fall_a_restart_and_a_burst():
    samples = [sample(10 * k, 100 + 0.01 * k, rec=50_000 * k, overruns=10 * k) for k in range(10)]
    samples[6]["up"] = False                                  # fell at 60 s
    for s in samples[7:]:
        s["services"]["motor_sim"]["pid"] = 200               # restarted
    samples[8]["services"]["recorder"]["pid"] = None          # not sampled once
    samples[9]["services"]["motor_sim"]["overruns"] = 5000    # 4930 overruns in 10 s at 1 kHz
    r = summarize(samples, warmup_s=20, nominal_hz={"motor_sim": 1000.0})
    assert r["duration_s"] == 90 and r["fell"] and r["fell_at_s"] == 60 and r["falls"] == 1
    assert r["restarts"] == {"recorder": 0, "planner": 0, "interpolator": 0, "motor_sim": 1}
    assert r["rss_slope_mb_per_h"]["recorder"] == pytest.approx(3.6, abs=0.01)
    assert r["recording_mb_per_s"] == pytest.approx(0.005)
    assert [(b["service"], b["t_s"]) for b in r["overrun_bursts"]] == [("motor_sim", 90)]
    assert overrun_bursts(samples[:3], {"motor_sim": 1000.0}) == []


def test_falls_reset_between_samples_are_each_counted_and_rates_use_the_runs_sim_time():
    samples = [sample(10 * k, 100.0, rec=100_000 * k) for k in range(7)]
    for k, s in enumerate(samples):          # episodes reset at 30 s: the episode's clock goes back
        s["sim_t_s"] = 10.0 * k if k < 3 else 10.0 * (k - 3)
        s["run_sim_t_s"] = 10.0 * k
    samples[2]["up"] = samples[5]["up"] = False
    r = summarize(samples, warmup_s=0, nominal_hz={})
    assert r["falls"] == 2 and r["fall_times_s"] == [20, 50] and r["fell_at_s"] == 20
    assert r["recording_mb_per_s"] == pytest.approx(0.01) and r["realtime_factor"] == pytest.approx(1.0)


def test_proc_readers_of_this_process():
    import os
    assert rss_mb(os.getpid()) > 1 and cpu_s(os.getpid()) > 0
    assert rss_mb(2 ** 22 + 12345) is None and cpu_s(2 ** 22 + 12345) is None
