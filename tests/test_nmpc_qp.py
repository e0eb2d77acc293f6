"""NMPC QP: an updated OSQP problem equals a freshly built one; the plan message carries what the issue asks."""
import dataclasses

import numpy as np
import pytest

from shared.config import load_stack_config
from shared.messages import Plan, State, VelocityCommand
from shared.robot.stance import nominal_qpos
from services.planner.nmpc.backends.osqp import OsqpBackend
from services.planner.nmpc.solver import Nmpc


@pytest.fixture(scope="module")
def nmpc():
    """The NMPC on the OSQP path (the paper's form; the default backend is Riccati-ADMM)."""
    cfg = load_stack_config(sets=("planner.nmpc.qp_backend=osqp",))
    return cfg, Nmpc(cfg.planner)


class Capture(OsqpBackend):
    """The real backend, remembering the data and the warm start of its last solve."""

    def solve(self, Ax, q, l, u, dt=None, hess=None):
        self.last = (Ax.copy(), q.copy(), l.copy(), u.copy(), self.y.copy())
        return super().solve(Ax, q, l, u, dt, hess)


def test_updated_qp_equals_freshly_built_qp(nmpc):
    cfg, n = nmpc
    nc = cfg.planner.nmpc
    D, E = n.backend.D, n.backend.E
    args = (n.form.cost.P, n.A.copy(), n.form.lower, n.form.upper, nc.admm_iters, nc.osqp_rho,
            nc.osqp_sigma, nc.osqp_alpha, D, E, nc.osqp_scaling)
    cap = Capture(*args)
    n.backend = cap
    rng = np.random.default_rng(5)
    q0 = nominal_qpos(cfg.planner.stance)
    walk = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.4, vy=0.0, wz=0.0, height=0.65)
    for k in range(4):                      # a few ticks so the updated problem has a history
        v = rng.normal(0, 0.05, 24)
        n.plan(State(seq=k, t_ns=k * 10_000_000, q=q0, v=v, fell=False), walk)
    Ax, q, l, u, y = cap.last
    fresh = OsqpBackend(*args)
    fresh.y = y
    d_fresh, r_fresh = fresh.solve(Ax, q, l, u)
    cap.y = y                               # the long-lived instance, updated tick after tick
    d_upd, r_upd = cap.solve(Ax, q, l, u)
    assert r_fresh.iterations == r_upd.iterations == nc.admm_iters
    assert np.all(np.isfinite(d_fresh))
    np.testing.assert_allclose(d_upd, d_fresh, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cap.y, fresh.y, rtol=1e-9, atol=1e-9)


def test_backend_observers_see_every_qp_it_solves(nmpc):
    """The observer hook (used to record planner QPs) is called once per solve with that solve's QP."""
    cfg, n = nmpc
    nc = cfg.planner.nmpc
    cap = Capture(n.form.cost.P, n.A.copy(), n.form.lower, n.form.upper, nc.admm_iters, nc.osqp_rho,
                  nc.osqp_sigma, nc.osqp_alpha, n.backend.D, n.backend.E, nc.osqp_scaling)
    n.backend = cap
    q0 = nominal_qpos(cfg.planner.stance)
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.2, vy=0.0, wz=0.0, height=0.65)
    n.plan(State(seq=0, t_ns=19 * 10_000_000, q=q0, v=np.zeros(24), fell=False), cmd)   # past the first tick
    seen = []
    cap.observers.append(lambda qp: seen.append(qp.copy()))
    for k in range(3):
        n.plan(State(seq=k, t_ns=(20 + k) * 10_000_000, q=q0, v=np.zeros(24), fell=False), cmd)
        Ax, q, l, u, _ = cap.last
        rec = seen[-1]
        for a, b in ((rec.Ax, Ax), (rec.q, q), (rec.l, l), (rec.u, u)):
            np.testing.assert_array_equal(a, b)
        assert rec.dt.shape == (n.n,) and np.all(rec.dt > 0)
    assert len(seen) == 3                  # one SQP iteration (one QP) per tick after the first


def test_plan_carries_timing_residuals_and_margins(nmpc):
    cfg, n = nmpc
    q0 = nominal_qpos(cfg.planner.stance)
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.3, vy=0.0, wz=0.0, height=0.65)
    p = n.plan(State(seq=9, t_ns=100_000_000, q=q0, v=np.zeros(24), fell=False), cmd)
    p = Plan.decode(dataclasses.replace(p, seq=1).encode())
    N = n.n
    assert p.mode == "nmpc" and p.backend == "osqp" and p.t_ns == 100_000_000
    assert p.knots_s.shape == (N + 1,) and p.q.shape == (N + 1, 24) and p.tau.shape == (2, 18)
    assert p.forces.shape == (N, 4, 3) and p.contact.shape == (N, 4)
    for key in ("qp_data", "qp_step", "qp_update", "qp_admm", "line_search", "total"):
        assert p.timing_ms[key] >= 0
    assert p.timing_ms["total"] >= p.timing_ms["qp_step"]
    for key in ("primal", "dual", "violation"):
        assert key in p.residuals
    for key in ("friction", "joint_position", "joint_velocity", "torque", "collision"):
        assert key in p.margins
    # the margins and the cost are those of the plan itself (not of a rejected line-search trial)
    from services.planner.nmpc.formulation import STAGE_ROWS
    G = n.constraints(n.z, n.z[:48])
    coll = G[48:48 + N * STAGE_ROWS].reshape(N, STAGE_ROWS)[:, -2:]
    assert p.margins["collision"] == pytest.approx(coll.min() + cfg.planner.nmpc.foot_distance_min, abs=1e-12)
    assert p.residuals["cost"] == pytest.approx(n.form.cost.value(n.z), rel=1e-12)
    if N == 32:
        assert n.size["n_variables"] == 2004         # the paper's count at dt = 25 ms
    # swing contacts carry no force in the plan (6)
    swing = p.contact == 0
    assert np.abs(p.forces[swing]).max() < 1.0


def test_shift_interpolates_every_column_like_numpy_interp():
    from services.planner.nmpc.solver import _interp_rows
    rng = np.random.default_rng(0)
    for _ in range(200):
        xp = np.cumsum(rng.random(rng.integers(2, 10)) + 0.01)
        fp = rng.normal(size=(len(xp), 5))
        x = np.concatenate([rng.uniform(xp[0] - 1, xp[-1] + 1, 20), xp])   # outside, inside, at the knots
        ref = np.stack([np.interp(x, xp, fp[:, j]) for j in range(5)], axis=1)
        np.testing.assert_allclose(_interp_rows(x, xp, fp), ref, rtol=0, atol=1e-12)


def test_riccati_backend_plans_say_so_and_its_step_equals_the_numpy_reference():
    from services.planner.nmpc.backends.riccati import RiccatiBackend
    # the compiled backend in double against the reference (single: tests/test_riccati.py)
    cfg = load_stack_config(sets=("planner.nmpc.qp_backend=riccati", "planner.nmpc.riccati_precision=double"))
    n = Nmpc(cfg.planner)
    assert isinstance(n.backend, RiccatiBackend) and n.backend.impl == "compiled" and not n.backend.admm.single
    nc = cfg.planner.nmpc
    ref = RiccatiBackend(n.lay, n.form.cost.P, n.A, n.form.box_columns, n.dt, nc.admm_iters, nc.osqp_rho,
                         nc.osqp_sigma, nc.osqp_alpha, n.backend.conv.D, n.backend.conv.E, impl="numpy")
    seen = []
    solve = n.backend.solve

    def both(Ax, q, l, u, dt, hess=None):
        ref.y = n.backend.y.copy()             # the same dual warm start
        d_ref, _ = ref.solve(Ax, q, l, u, dt, hess)
        d, r = solve(Ax, q, l, u, dt, hess)
        seen.append(np.abs(d - d_ref).max() / max(1.0, np.abs(d_ref).max()))
        return d, r
    n.backend.solve = both
    q0 = nominal_qpos(cfg.planner.stance)
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.3, vy=0.0, wz=0.0, height=0.65)
    for k in range(2):
        p = n.plan(State(seq=k, t_ns=k * 10_000_000, q=q0, v=np.zeros(24), fell=False), cmd)
    p = Plan.decode(dataclasses.replace(p, seq=1).encode())
    assert p.backend == "riccati" and p.mode == "nmpc"
    assert np.all(np.isfinite(p.q)) and p.residuals["alpha"] > 0
    assert p.timing_ms["qp_step"] >= p.timing_ms["qp_admm"] > 0
    assert len(seen) == nc.init_iterations + 1 and max(seen) <= 1e-9


def test_unknown_qp_backend_is_a_config_error():
    from shared.errors import ConfigError
    with pytest.raises(ConfigError, match="riccati"):
        load_stack_config(sets=("planner.nmpc.qp_backend=qpoases",))
