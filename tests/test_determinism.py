"""Lockstep determinism: same seed -> same trajectory; in-process harness == Zenoh stack, sample for sample."""
import dataclasses
import os
import signal

import numpy as np
import pytest

from shared.config import load_stack_config
from services.commander.profiles import load_scenario
from wbmpc.run import run_scenario

pytestmark = [pytest.mark.slow, pytest.mark.lockstep_stack]   # lockstep only: may run beside other tests
DURATION = 2.5      # the demo scenario pushes at 2.0 s for 0.1 s


def _cfg(base_port):
    cfg = load_stack_config(mode="lockstep", seed=7)
    return dataclasses.replace(cfg, transport=dataclasses.replace(cfg.transport, base_port=base_port))


@pytest.fixture
def run_dirs(tmp_path):
    made = []

    def make(name):
        d = tmp_path / name
        (d / "logs").mkdir(parents=True)
        made.append(d)
        return d
    yield make
    for d in made:                       # safety net: stop any supervisord left by a failed run
        pidf = d / "supervisord.pid"
        if pidf.exists():
            try:
                os.kill(int(pidf.read_text()), signal.SIGTERM)
            except (ProcessLookupError, ValueError):
                pass


def _run(cfg, transport, run_dir):
    scen = load_scenario("scenarios/demo.yaml", cfg.commands, cfg.motor_sim.push_bodies)
    summary, trace = run_scenario(cfg, scen.events, DURATION, transport, run_dir, None, None)
    return summary, trace.arrays()


def test_inproc_runs_with_same_seed_are_identical(run_dirs, base_port):
    cfg = _cfg(base_port)
    _, (t1, q1, v1) = _run(cfg, "inproc", run_dirs("a"))
    _, (t2, q2, v2) = _run(cfg, "inproc", run_dirs("b"))
    assert len(t1) == int(DURATION * 1000) + 1
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(v1, v2)


def test_zenoh_lockstep_equals_inproc_and_repeats(run_dirs, base_port):
    cfg = _cfg(base_port)
    s_in, (t0, q0, v0) = _run(cfg, "inproc", run_dirs("inproc"))
    s_z1, (t1, q1, v1) = _run(cfg, "zenoh", run_dirs("zenoh1"))
    s_z2, (t2, q2, v2) = _run(cfg, "zenoh", run_dirs("zenoh2"))
    for t, q, v in ((t1, q1, v1), (t2, q2, v2)):
        np.testing.assert_array_equal(t, t0)
        np.testing.assert_array_equal(q, q0)
        np.testing.assert_array_equal(v, v0)
    # the push at 2.0 s really happened in all runs (lateral base velocity after it)
    after = (t0 > 2.05e9) & (t0 < 2.3e9)
    assert np.abs(v0[after, 1]).max() > 0.01
    assert s_z1["interpolator"]["fallback_ticks"] == s_in["interpolator"]["fallback_ticks"]
    assert s_z1["messages"]["bad_dropped"] == 0
