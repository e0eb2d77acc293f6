"""NMPC closed loop (in process, lockstep, delay = one planner period, paper PD gains, no model randomisation).

Each scenario runs the whole stack's cores for its full duration and checks the issue's criteria,
with each QP backend: OSQP on the paper's form and Riccati-ADMM on the stagewise form (20 ADMM
iterations, the default).
"""
import dataclasses

import pytest

from shared.config import load_stack_config
from services.commander.profiles import load_scenario
from wbmpc.run import run_scenario

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]
BACKENDS = pytest.mark.parametrize("qp", ["osqp", "riccati"])


def _cfg(qp):
    cfg = load_stack_config(sets=("planner.mode=nmpc", f"planner.nmpc.qp_backend={qp}"), mode="lockstep")
    period = 1.0 / cfg.planner.rate_hz
    return dataclasses.replace(cfg, lockstep=dataclasses.replace(cfg.lockstep, delay_s=period))


def _run(tmp_path, scenario, qp):
    cfg = _cfg(qp)
    scen = load_scenario(scenario, cfg.commands, cfg.motor_sim.push_bodies)
    summary, trace = run_scenario(cfg, scen.events, scen.duration_s, "inproc", tmp_path, None, None)
    assert summary["planner"]["backend"] == qp
    print(scenario, qp, {k: summary[k] for k in ("fell", "torso_height_m", "base_velocity")},
          "planner total median", round(summary["planner"]["total_ms"]["median"], 2), "ms")
    return scen, summary, trace


def _mean_last(trace, seconds, index):
    from wbmpc.summary import heading_velocities
    t, q, v = trace.arrays()
    sel = t >= t[-1] - int(seconds * 1e9)
    return float(heading_velocities(q[sel], v[sel])[:, index].mean())


@BACKENDS
def test_walk_forward_half_a_metre_per_second(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/walk_forward.yaml", qp)
    assert scen.duration_s >= 6.0
    assert not s["fell"]
    assert 0.4 <= _mean_last(trace, 3.0, 0) <= 0.6


@BACKENDS
def test_walk_lateral(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/walk_lateral.yaml", qp)
    assert not s["fell"]
    vy = _mean_last(trace, 3.0, 1)
    assert abs(vy - 0.3) <= 0.25 * 0.3, vy


@BACKENDS
def test_turn(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/turn.yaml", qp)
    assert not s["fell"]
    wz = _mean_last(trace, 3.0, 2)
    assert abs(wz - 1.0) <= 0.25 * 1.0, wz


@BACKENDS
def test_stand_then_lateral_push(tmp_path, qp):
    scen, s, trace = _run(tmp_path, "scenarios/push_lateral.yaml", qp)
    assert any(ev.KIND == "cmd_push" and abs(ev.force[1]) >= 40 for _, ev in scen.events)
    assert not s["fell"]
