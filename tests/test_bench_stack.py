"""`wbmpc bench stack`: its figures come from the services' diags; the command runs the real
supervised stack and writes the documented JSON keys with sane values (figures not checked)."""
import json

import pytest

from shared.messages import Plan
from wbmpc.bench_stack import SERVICES, cpu_cores_from_diags, stack_figures


def _diag(cpu_s, wall_s, **kw):
    return {"cpu_s": cpu_s, "cpu_wall_s": wall_s, "cpu_cores": 0.0, **kw}


def test_cpu_cores_are_read_from_each_services_diag():
    """cores = the service's CPU seconds over its own wall seconds between the window's first and
    last diag (the diag's own cpu_cores of one period is not what the window uses); a service
    without CPU figures in its diag gives None and no total."""
    per = {"planner": 0.6, "interpolator": 0.1, "motor_sim": 0.35, "recorder": 0.12}
    diags = {}
    for s, c in per.items():
        # diags every 0.5 s of bench time; the service's own clock starts at 7 s
        diags[s] = [(t, _diag(cpu_s=3.0 + c * t, wall_s=7.0 + t)) for t in (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)]
    r = stack_figures(diags, [], {}, t0=0.4, t1=2.2, io_dt_s=0.001)
    for s, c in per.items():
        assert r["cpu_cores"][s] == pytest.approx(c)
    assert r["cpu_cores"]["total"] == pytest.approx(sum(per.values()))
    diags["recorder"] = [(t, {"received": 1}) for t in (0.5, 1.0)]
    r = stack_figures(diags, [], {}, t0=0.4, t1=2.2, io_dt_s=0.001)
    assert r["cpu_cores"]["recorder"] is None and r["cpu_cores"]["total"] is None
    assert cpu_cores_from_diags({"x": 1}, {"x": 2}) is None


def test_gc_pauses_are_read_from_each_services_diag():
    """gc_max_ms: the longest pause any diag in the window reports (each carries the longest since
    the diag before, so the window's first diag, covering the time before it, is not counted);
    gc_cores: paused seconds over the window's wall seconds."""
    diags = {s: [(t, _diag(cpu_s=t, wall_s=t, gc_s=0.01 * t, gc_max_ms=m, gc_collections=int(10 * t)))
                 for t, m in ((0.0, 50.0), (0.5, 1.0), (1.0, 7.0), (1.5, 2.0), (3.0, 90.0))]
             for s in SERVICES}
    r = stack_figures(diags, [], {}, t0=0.0, t1=2.0, io_dt_s=0.001)
    for s in SERVICES:
        assert r["gc_max_ms"][s] == 7.0 and r["gc_cores"][s] == pytest.approx(0.01)


def test_longest_puts_are_read_from_each_services_diag():
    """put_max_ms: as gc_max_ms, the longest put any diag in the window reports, the window's
    first diag not counted; None for a service whose diags do not carry it."""
    diags = {s: [(t, _diag(cpu_s=t, wall_s=t, put_ms_max=m)) for t, m in ((0.0, 40.0), (0.5, 0.3), (1.0, 2.5), (3.0, 80.0))]
             for s in SERVICES if s != "recorder"}
    diags["recorder"] = [(t, _diag(cpu_s=t, wall_s=t)) for t in (0.0, 1.0)]
    r = stack_figures(diags, [], {}, t0=0.0, t1=2.0, io_dt_s=0.001)
    assert r["put_max_ms"] == {**{s: 2.5 for s in SERVICES if s != "recorder"}, "recorder": None}


def test_plant_and_interpolator_figures_from_diags():
    ms = [(0.0, _diag(0, 0, sim_time_s=1.0, ticks=1000, ticks_new_setpoint=990, overruns=3, physics_s=0.2, physics_cpu_s=0.1,
                      latency_ticks_0=0, latency_ticks_1=900, latency_ticks_2=90, latency_ticks_3=0)),
          (1.0, _diag(0.3, 1.0, sim_time_s=1.98, ticks=1980, ticks_new_setpoint=1960, overruns=5, physics_s=0.45, physics_cpu_s=0.3,
                      latency_ticks_0=0, latency_ticks_1=1850, latency_ticks_2=100, latency_ticks_3=20))]
    ip = [(0.0, _diag(0, 0, ticks=500, sim_t_ns=1_000_000_000)),
          (1.0, _diag(0.1, 1.0, ticks=1480, sim_t_ns=1_980_000_000))]
    r = stack_figures({"motor_sim": ms, "interpolator": ip}, [], {}, 0.0, 1.0, io_dt_s=0.001)
    assert r["realtime_factor"] == pytest.approx(0.98)
    assert r["setpoints_used_fraction"] == pytest.approx(970 / 980)
    assert r["latency_ms"] == {"median": 1.0, "p99": 3.0, "samples": 950 + 10 + 20}
    assert r["interpolator_hz"] == pytest.approx(1000.0)
    assert r["loops"]["motor_sim"]["overruns"] == 2
    assert r["motor_sim_physics_cores"] == pytest.approx(0.25)
    assert r["motor_sim_physics_cpu_cores"] == pytest.approx(0.2)


def _plan(t_ns, n, total_ms):
    import numpy as np
    K = n + 1
    return Plan(seq=0, t_ns=t_ns, mode="nmpc", backend="riccati", knots_s=np.linspace(0.0, 0.8, K),
                q=np.zeros((K, 24)), v=np.zeros((K, 24)), tau=np.zeros((2, 18)), forces=np.zeros((n, 4, 3)),
                contact=np.ones((n, 4)), timing_ms={"total": total_ms}, residuals={}, margins={})


def test_the_coarse_plans_share_and_each_levels_tick_from_the_plans():
    """planner_coarse_fraction: plans with fewer knots than the fine NMPC's (32) over all in the
    window; each level's tick median and p90 from its own plans; the plan rate counts both."""
    plans = [(0.01 * i, _plan(10_000_000 * i, 16 if 30 <= i < 70 else 32, 3.0 if 30 <= i < 70 else 7.0))
             for i in range(100)]
    r = stack_figures({}, plans, {}, t0=0.0, t1=2.0, io_dt_s=0.001, fine_knots=32)
    assert r["planner_coarse_fraction"] == pytest.approx(0.4)
    assert r["planner_tick_ms_fine"] == {"median": 7.0, "p90": 7.0, "plans": 60}
    assert r["planner_tick_ms_coarse"] == {"median": 3.0, "p90": 3.0, "plans": 40}
    assert r["planner_hz"] == pytest.approx(100.0) and r["planner_tick_ms"]["median"] == 7.0
    coarse_only = [(t, p) for t, p in plans if len(p.knots_s) == 17]
    r = stack_figures({}, coarse_only, {}, t0=0.0, t1=2.0, io_dt_s=0.001, fine_knots=32)
    assert r["planner_coarse_fraction"] == 1.0 and r["planner_tick_ms_fine"]["plans"] == 0


@pytest.mark.slow
def test_bench_stack_command_writes_sane_figures(tmp_path, base_port):
    from wbmpc.cli import main
    out = tmp_path / "stack.json"
    assert main(["bench", "stack", "--duration", "5", "--qp", "riccati", "--isolated-ticks", "10",
                 "--base-port", str(base_port), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert isinstance(r["fell"], bool) and r["qp_backend"] == "riccati"
    for s in SERVICES:
        assert 0.0 < r["cpu_cores"][s] < 2.5, (s, r["cpu_cores"])
    assert r["cpu_cores"]["total"] == pytest.approx(sum(r["cpu_cores"][s] for s in SERVICES))
    assert 0.05 < r["realtime_factor"] < 1.5
    assert 0.0 < r["motor_sim_physics_cores"] <= 1.05      # (MuJoCo times mj_step by the wall clock)
    # mj_step's CPU is part of motor_sim's (measured over the same window from the same diags)
    assert 0.0 < r["motor_sim_physics_cpu_cores"] <= r["cpu_cores"]["motor_sim"] + 0.02
    for s in SERVICES:
        assert r["gc_max_ms"][s] is not None and r["gc_max_ms"][s] >= 0 and 0 <= r["gc_cores"][s] < 1, s
        assert r["put_max_ms"][s] is not None and r["put_max_ms"][s] >= 0, s
    assert 0 < r["interpolator_hz"] < 1500 and 0 <= r["setpoints_used_fraction"] <= 1
    assert r["planner_hz"] > 0 and r["planner_tick_ms"]["median"] > 0 and r["planner_tick_ms"]["p90"] > 0
    assert 0.0 <= r["planner_coarse_fraction"] <= 1.0
    assert r["planner_tick_ms_fine"]["plans"] + r["planner_tick_ms_coarse"]["plans"] > 0
    assert r["planner_isolated_tick_ms"] > 0 and r["host_mj_step_us"]["median"] > 0
    # the planner alone timed again after the stack (the host's speed moves)
    assert r["planner_isolated_after"]["ticks"] == 10 and r["planner_isolated_after"]["median"] > 0
    assert r["host_mj_step_us_after"]["median"] > 0
    assert 0 <= r["latency_ms"]["median"] <= r["latency_ms"]["p99"] and r["latency_ms"]["samples"] > 0
    assert r["loops"]["motor_sim"]["rate_hz"] > 0 and r["loops"]["interpolator"]["period_ms"]["p99"] > 0
