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


def test_a_clock_reset_rebuilds_a_planner_without_reset_and_keeps_the_command_in_force(cfgs):
    cfg = cfgs["realtime"]
    Recording.built = 0
    step = PlannerStep(cfg, make=Recording)
    step.tick([state(cfg, 500 * MS)], [vel(0.4, t_apply_ns=100 * MS)])
    old = step.planner
    plan = step.tick([state(cfg, 0)])                   # motor_sim restarted: its clock is at 0
    assert step.counts["clock_resets"] == 1 and Recording.built == 2 and step.planner is not old
    assert plan.t_ns == 0 and plan.seq == 1
    assert step.planner.calls[0][1].vx == 0.4 and step.planner.calls[0][1].t_apply_ns == 0
    assert any("planner started over" in text for _, text in step.notes.drain())


def test_the_diag_figures_name_the_planner_mode(cfgs):
    step = PlannerStep(cfgs["realtime"])
    step.tick([state(cfgs["realtime"], 0)])
    f = step.figures()
    assert f["mode"] == "static" and f["plans"] == 1 and f["total_ms"] >= 0.0


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def _walk_states(cfg, t0_ns, n, vx):
    """n states 10 ms apart, the base moving forward at vx [m/s] (enough to make the plans differ)."""
    out = []
    for i in range(n):
        s = state(cfg, t0_ns + 10 * i * MS)
        q = s.q.copy()
        q[0] += vx * 0.01 * i
        v = np.zeros(NV)
        v[0] = vx
        out.append(State(seq=s.seq, t_ns=s.t_ns, q=q, v=v, fell=False))
    return out


FLOATS = ("q", "v", "tau", "forces")


@pytest.mark.parametrize("backend, exact", [("riccati", True), ("osqp", False)])
def test_a_clock_reset_starts_the_nmpc_over_in_place_as_a_new_one(backend, exact):
    """The NMPC (with its delay prediction) is reset, not rebuilt: after a walk and a reset it makes
    the same plans as a planner just built (no warm start, gait, rollout or dual left over: any of
    them moves a plan by far more than 1e-9), from the same states and command. Riccati-ADMM: bit
    for bit; OSQP: to 1e-9 (its workspace after updates differs from a fresh setup in the last
    bits: 4.5e-18 here)."""
    cfg = load_stack_config(mode="lockstep", sets=(f"planner.nmpc.qp_backend={backend}",))
    used = PlannerStep(cfg)
    inner = used.planner
    used.tick(_walk_states(cfg, 0, 1, 0.0), [vel(0.5)])
    for st in _walk_states(cfg, 20 * MS, 12, 0.5):    # lockstep: one plan per state at a period multiple
        used.tick([st])
    fresh = PlannerStep(cfg)
    fresh.add_commands([vel(0.3)])
    used.add_commands([vel(0.3)])
    states = _walk_states(cfg, 0, 6, 0.3)             # the clock back at 0: a reset
    for st in states:
        a, b = fresh.tick([st]), used.tick([st])
        assert (a is None) == (b is None)
        if a is None:
            continue
        assert a.t_start_ns == b.t_start_ns
        for f in ("knots_s", "contact", *FLOATS):
            x, y = getattr(a, f), getattr(b, f)
            assert np.array_equal(x, y) if exact or f not in FLOATS else np.allclose(x, y, rtol=0, atol=1e-9), \
                (f, float(np.max(np.abs(x - y))))
        for d in ("residuals", "margins"):
            x, y = getattr(a, d), getattr(b, d)
            assert x == y if exact else (x.keys() == y.keys() and np.allclose(list(x.values()), list(y.values()),
                                                                             rtol=1e-9, atol=1e-9)), d
    assert used.counts["clock_resets"] == 1 and used.planner is inner      # reset in place


def test_repeated_clock_resets_do_not_grow_the_planners_memory():
    """Each reset rebuilt the NMPC (CasADi model, formulation, backend): +26 MB of resident memory at
    the first reset here and +1-5 MB at each one after (+46 MB in a real-time soak), the heap glibc
    keeps. Reset in place: flat."""
    cfg = load_stack_config(mode="realtime")
    step = PlannerStep(cfg)
    t = [0]

    def episode(n=8):
        for st in _walk_states(cfg, 0, n, 0.2):
            step.tick([st])
        t[0] += 1
    episode()
    before = _rss_mb()
    for _ in range(4):
        episode()
    grown = _rss_mb() - before
    assert step.counts["clock_resets"] == 4
    assert grown < 5.0, f"{grown:.1f} MB over 4 resets"
