"""The planner step (services/planner/step.py): command book, plan ticks, states, clock resets."""
import numpy as np
import pytest

from shared.config import load_stack_config
from shared.messages import State, VelocityCommand
from shared.robot.layout import NV
from shared.robot.stance import nominal_qpos
from services.planner.core import make_planner
from services.planner.step import PlannerStep

MS = 1_000_000
SETS = ("planner.mode=static",)          # the real static-balance planner: fast to build and to run


class Recording:
    """A real planner that keeps what the step handed it."""

    built = 0

    def __init__(self, cfg):
        Recording.built += 1
        self.inner = make_planner(cfg)
        self.calls = []

    def plan(self, state, command):
        self.calls.append((state.t_ns, command))
        return self.inner.plan(state, command)


@pytest.fixture
def cfgs():
    return {m: load_stack_config(mode=m, sets=SETS) for m in ("realtime", "lockstep")}


def state(cfg, t_ns):
    return State(seq=t_ns // MS, t_ns=t_ns, q=nominal_qpos(cfg.planner.stance), v=np.zeros(NV), fell=False)


def vel(vx, t_apply_ns=0, seq=0):
    return VelocityCommand(seq=seq, t_ns=0, t_apply_ns=t_apply_ns, vx=vx, vy=0.0, wz=0.0, height=0.6)


def test_lockstep_plans_on_the_period_multiples_with_their_seq(cfgs):
    cfg = cfgs["lockstep"]
    step = PlannerStep(cfg, make=Recording)
    out = [step.tick([state(cfg, t * MS)]) for t in range(0, 31)]
    made = [(i, p) for i, p in enumerate(out) if p is not None]
    assert [i for i, _ in made] == [0, 10, 20, 30]                  # 100 Hz, 1 ms states
    assert [p.seq for _, p in made] == [0, 1, 2, 3]
    assert [p.t_ns for _, p in made] == [0, 10 * MS, 20 * MS, 30 * MS]
    assert step.counts["plans"] == 4 and step.last_t == 30 * MS


def test_the_default_book_stands_and_commands_apply_on_receipt_or_at_their_time(cfgs):
    cfg = cfgs["realtime"]
    step = PlannerStep(cfg, make=Recording)
    step.tick([state(cfg, 0)])
    step.tick([state(cfg, 5 * MS)], [vel(0.3), vel(0.5, t_apply_ns=20 * MS, seq=1)])
    step.tick([state(cfg, 10 * MS)])
    step.tick([state(cfg, 25 * MS)])
    cmds = [(t, c.vx, c.height) for t, c in step.planner.calls]
    assert cmds == [(0, 0.0, cfg.commands.default_height), (5 * MS, 0.3, 0.6), (10 * MS, 0.3, 0.6),
                    (25 * MS, 0.5, 0.6)]


def test_realtime_plans_from_the_newest_state_and_counts_the_rest(cfgs):
    cfg = cfgs["realtime"]
    step = PlannerStep(cfg, make=Recording)
    plan = step.tick([state(cfg, t * MS) for t in (1, 3, 2, 4)])
    assert plan.t_ns == 4 * MS
    assert step.tick([state(cfg, 4 * MS)]) is None and step.tick([]) is None
    assert step.counts["states_skipped"] == 2 and step.counts["states_old"] == 2


def test_a_clock_reset_rebuilds_the_planner_and_keeps_the_command_in_force(cfgs):
    cfg = cfgs["realtime"]
    Recording.built = 0
    step = PlannerStep(cfg, make=Recording)
    step.tick([state(cfg, 500 * MS)], [vel(0.4, t_apply_ns=100 * MS)])
    old = step.planner
    plan = step.tick([state(cfg, 0)])                   # motor_sim restarted: its clock is at 0
    assert step.counts["clock_resets"] == 1 and Recording.built == 2 and step.planner is not old
    assert plan.t_ns == 0 and plan.seq == 1
    assert step.planner.calls[0][1].vx == 0.4 and step.planner.calls[0][1].t_apply_ns == 0
    assert any("planner rebuilt" in text for _, text in step.notes.drain())


def test_the_diag_figures_name_the_planner_mode(cfgs):
    step = PlannerStep(cfgs["realtime"])
    step.tick([state(cfgs["realtime"], 0)])
    f = step.figures()
    assert f["mode"] == "static" and f["plans"] == 1 and f["total_ms"] >= 0.0
