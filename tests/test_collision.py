"""Self-collision: the full sphere model (h, J_h against finite differences and against the plant's
sites), the CBF terms (J_h, J_h_dot v against finite differences), and the CBF row in the QP
(exactly linear, independent of the guess, carried by both backends)."""
import dataclasses

import casadi as ca
import mujoco
import numpy as np
import pytest

from shared.config import load_stack_config
from shared.messages import State, VelocityCommand
from shared.robot import MODEL_PATH
from shared.robot import collision as spheres
from shared.robot.conventions import mujoco_to_planner
from shared.robot.layout import NV
from shared.robot.stance import nominal_qpos
from services.planner.nmpc import collision
from services.planner.nmpc.model import CasadiRobot


@pytest.fixture(scope="module")
def robot():
    return CasadiRobot()


@pytest.fixture(scope="module")
def stance():
    return nominal_qpos(load_stack_config().planner.stance)


def _random_states(stance, n, seed):
    """MuJoCo (qpos, qvel) near the nominal stance: joints and base moved, random velocities."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = stance.copy()
        q[7:] += rng.uniform(-0.3, 0.3, q.size - 7)
        q[:3] += rng.uniform(-0.1, 0.1, 3)
        ax = rng.normal(size=3)
        ang = rng.uniform(0, 0.4)
        q[3:7] = np.r_[np.cos(ang / 2), np.sin(ang / 2) * ax / np.linalg.norm(ax)]
        out.append((q, rng.normal(size=NV)))
    return out


def _plant_distances(m, d, qpos):
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return spheres.SiteDistances(m).pairs(d)


def test_spheres_are_the_model_files_sites():
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    assert len(spheres.PAIRS) == 19 and len(set(spheres.PAIRS)) == 19
    for name, (body, pos, r) in spheres.SPHERES.items():
        s = m.site(spheres.site(name))
        assert m.body(s.bodyid[0]).name == body
        np.testing.assert_allclose(s.pos, pos, atol=1e-12)
        assert s.size[0] == pytest.approx(r)


def test_full_model_distances_equal_the_plants_and_are_positive_standing(robot, stance):
    f = collision.distance_function(robot, "full", 0.0)
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    h0 = np.array(f(mujoco_to_planner(stance, np.zeros(NV))[0])[0]).ravel()
    assert h0.shape == (19,) and h0.min() > 0.05        # every pair apart by > 5 cm standing
    np.testing.assert_allclose(h0, _plant_distances(m, d, stance), atol=1e-9)
    hs = np.array(collision.distance_function(robot, "simple", 0.05)(
        mujoco_to_planner(stance, np.zeros(NV))[0])[0]).ravel()
    assert hs.min() > 0                                 # the simple model too
    fs = collision.distance_function(robot, "simple", 0.05)
    for qpos, _ in _random_states(stance, 5, 1):
        q, _ = mujoco_to_planner(qpos, np.zeros(NV))
        np.testing.assert_allclose(np.array(f(q)[0]).ravel(), _plant_distances(m, d, qpos), atol=1e-9)
        # the plant's foot-plane distance is the simple model's rows + their minimum distance
        groups = spheres.SiteDistances(m).by_group(d)
        assert groups["foot_plane"] == pytest.approx(np.array(fs(q)[0]).min() + 0.05, abs=1e-9)
        h = _plant_distances(m, d, qpos)
        for g, pairs in spheres.PAIR_GROUPS.items():
            assert groups[g] == pytest.approx(min(h[spheres.PAIRS.index(p)] for p in pairs), abs=1e-12)


def test_the_compiled_site_distances_equal_the_numpy_reference(stance):
    """The plant's per-tick distances (compiled) are the NumPy ones, apart and overlapping."""
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    fast, ref = spheres.SiteDistances(m, native=True), spheres.SiteDistances(m, native=False)
    assert fast.native and not ref.native
    crossed = stance.copy()
    crossed[7:] = np.random.default_rng(3).uniform(-1.5, 1.5, size=crossed.size - 7)   # legs and arms anywhere
    seen_negative = False
    for qpos, _ in [(stance, None), (crossed, None)] + _random_states(stance, 20, 7):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        v = fast.values(d)
        assert v.shape == (len(spheres.MEASURED_GROUPS),)
        np.testing.assert_allclose(v, ref.values(d), rtol=0, atol=1e-12)
        seen_negative |= bool((v < 0).any())
    assert seen_negative                      # overlapping spheres (h < 0) were among the cases
    with pytest.raises(ValueError, match="site_xpos"):
        fast._native.values(d.site_xpos[:-1], d.xpos, d.xmat)


def test_violation_monitor_counts_depth_and_duration():
    mon = spheres.ViolationMonitor(("a", "b"))
    for h in (0.01, -0.002, -0.005, 0.0, -0.001, 0.02):
        mon.update({"a": h, "b": 0.1}, 0.001)
    f = mon.figures()
    assert f["collision_a_violations"] == 2 and f["collision_a_depth_max_m"] == pytest.approx(0.005)
    assert f["collision_a_violated_s"] == pytest.approx(0.003) and f["collision_a_longest_s"] == pytest.approx(0.002)
    assert f["collision_a_m"] == 0.02 and f["collision_b_violations"] == 0 and f["collision_b_depth_max_m"] == 0.0


@pytest.mark.parametrize("model", ["full", "simple"])
def test_distance_jacobian_equals_finite_differences(robot, stance, model):
    f = collision.distance_function(robot, model, 0.05)
    eps = 1e-6
    for qpos, _ in _random_states(stance, 3, 2):
        q, _ = mujoco_to_planner(qpos, np.zeros(NV))
        J = np.array(f(q)[1])
        fd = np.stack([(np.array(f(q + eps * e)[0]).ravel() - np.array(f(q - eps * e)[0]).ravel()) / (2 * eps)
                       for e in np.eye(q.size)], axis=1)
        np.testing.assert_allclose(J, fd, atol=1e-7)


@pytest.mark.parametrize("model", ["full", "simple"])
def test_cbf_terms_equal_finite_differences_along_the_motion(robot, stance, model):
    """h_dot = J_h v and J_h_dot v = d/dt (J_h v) at fixed v, along q_dot = B(Theta) v."""
    cbf = collision.cbf_function(robot, model, 0.05)
    eps = 1e-6
    for qpos, qvel in _random_states(stance, 3, 3):
        q, v = mujoco_to_planner(qpos, qvel)
        h, J, jdv = (np.array(x) for x in cbf(q, v))
        qdot = np.array(robot.B(q[3:6])).dot(v)
        hp = np.array(cbf(q + eps * qdot, v)[0]).ravel()
        hm = np.array(cbf(q - eps * qdot, v)[0]).ravel()
        np.testing.assert_allclose(J @ v, (hp - hm) / (2 * eps), atol=1e-6)
        Jp = np.array(cbf(q + eps * qdot, v)[1])
        Jm = np.array(cbf(q - eps * qdot, v)[1])
        np.testing.assert_allclose(jdv.ravel(), (Jp @ v - Jm @ v) / (2 * eps), atol=1e-5)


def test_cbf_row_is_the_barrier_condition():
    rng = np.random.default_rng(4)
    h, J, jdv = rng.uniform(0.01, 0.1, 19), rng.normal(size=(19, NV)), rng.normal(size=19)
    v0, v1, dt, a1, a2 = rng.normal(size=NV), rng.normal(size=NV), 0.025, 7.0, 11.0
    A0, A1, c = collision.cbf_row(h, J, jdv, dt, a1, a2)
    vdot = (v1 - v0) / dt
    np.testing.assert_allclose(A0 @ v0 + A1 @ v1 + c, J @ vdot + jdv + (a1 + a2) * J @ v0 + a1 * a2 * h,
                               rtol=1e-12, atol=1e-12)


def test_a_violated_row_is_held_where_it_is():
    """The CBF of a row violated at the start state is the barrier of h - h0 (h_ddot + (alpha_1 +
    alpha_2) h_dot >= 0), of a satisfied one unchanged (the NMPC's bounds of such a row:
    ``test_the_nmpc_relaxes_the_rows_its_start_violates``)."""
    h0 = np.array([0.02, -0.03, 0.0])
    rng = np.random.default_rng(6)
    J, jdv = rng.normal(size=(3, NV)), rng.normal(size=3)
    v0, v1, dt, a1, a2 = rng.normal(size=NV), rng.normal(size=NV), 0.025, 7.0, 11.0
    A0, A1, c = collision.cbf_row(h0, J, jdv, dt, a1, a2)
    vdot = (v1 - v0) / dt
    held = np.where(h0 < 0, 0.0, h0)
    np.testing.assert_allclose(A0 @ v0 + A1 @ v1 + c, J @ vdot + jdv + (a1 + a2) * J @ v0 + a1 * a2 * held,
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("model, cbf", [("simple", False), ("full", False), ("full", True)])
def test_the_nmpc_relaxes_the_rows_its_start_violates(stance, model, cbf):
    """The collision rows' lower bounds at every knot are min(0, h(q_0)) of the state the plan starts
    from, the joint position limits widened to include q_0's joints: as built standing, the
    formulation's own bounds; with the right leg swung in under the left one, h(q_0) < 0; with a
    joint past its limit, that limit moved to it, at every knot, and nothing else."""
    from services.planner.nmpc.solver import Nmpc
    from shared.robot.layout import JOINT_NAMES, NJ, POSITION_LOWER
    cfg = load_stack_config(sets=(f"planner.nmpc.collision={model}", f"planner.nmpc.cbf={str(cbf).lower()}"))
    n = Nmpc(cfg.planner)
    assert (n.f_h is None) == cbf                 # with the CBF, h at the start comes from its terms
    relax_bounds = n._relax_bounds

    def relax(q):
        if cbf:
            n._set_cbf(np.concatenate([q, np.zeros(NV)]), n.dt)
        relax_bounds(q)
    n._relax_bounds = relax
    rows = n.form.collision_rows
    assert len(rows) == n.n * collision.n_rows(model)
    q, _ = mujoco_to_planner(stance, np.zeros(NV))
    n._relax_bounds(q)
    assert np.all(n.h0 >= 0)
    np.testing.assert_array_equal(n.lower, n.form.lower)
    np.testing.assert_array_equal(n.upper, n.form.upper)
    j = JOINT_NAMES.index("right_hip_abad")
    inward = []
    for a in (-0.6, 0.6):                         # whichever sign brings the right foot across
        qa = q.copy()
        qa[6 + j] += a
        n._relax_bounds(qa)
        inward.append((float(n.h0.min()), a))
    h_min, a = min(inward, key=lambda x: x[0])
    assert h_min < 0
    qa = q.copy()
    qa[6 + j] += a
    k = JOINT_NAMES.index("left_knee")
    qa[6 + k] = POSITION_LOWER[k] - 0.01          # a knee 0.01 rad past its limit (MuJoCo's limits are soft)
    n._relax_bounds(qa)
    np.testing.assert_array_equal(n.lower[rows], np.tile(np.minimum(0.0, n.h0), n.n))
    qj_rows = n.form.joint_position_rows
    np.testing.assert_array_equal(qj_rows, n.lay.r_box + np.arange(NJ * n.n))
    assert np.all(n.lower[qj_rows].reshape(n.n, NJ)[:, k] == qa[6 + k])
    from shared.robot.layout import POSITION_UPPER
    outside = np.flatnonzero((qa[6:NV] < POSITION_LOWER) | (qa[6:NV] > POSITION_UPPER))   # the knee, maybe the hip
    assert k in outside
    changed = np.flatnonzero((n.lower != n.form.lower) | (n.upper != n.form.upper))
    assert set(changed) <= set(rows) | set(qj_rows.reshape(n.n, NJ)[:, outside].ravel())
    assert set(qj_rows.reshape(n.n, NJ)[:, outside].ravel()) <= set(changed)
    assert n.stats["collision_relaxed"] >= 1 and n.stats["joint_limits_relaxed"] >= 1


# ------------------------------------------------------------------------------- in the NMPC's QP
@pytest.fixture(scope="module")
def full_cbf():
    """The NMPC with the full model and the CBF on Riccati-ADMM, one tick planned from a moving state."""
    from services.planner.nmpc.solver import Nmpc
    cfg = load_stack_config(sets=("planner.nmpc.collision=full", "planner.nmpc.cbf=true",
                                  "planner.nmpc.qp_backend=riccati", "planner.nmpc.init_iterations=1"))
    n = Nmpc(cfg.planner)
    q0 = nominal_qpos(cfg.planner.stance)
    v0 = np.random.default_rng(5).normal(scale=0.2, size=NV)
    seen = []
    n.backend.observers.append(lambda qp: seen.append(qp.copy()))
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.3, vy=0.0, wz=0.0, height=0.65)
    plan = n.plan(State(seq=0, t_ns=0, q=q0, v=v0, fell=False), cmd)
    return cfg, n, plan, seen


def test_cbf_rows_are_linear_and_do_not_depend_on_the_guess(full_cbf):
    cfg, n, plan, _ = full_cbf
    L = n.lay
    assert L.n_cbf == 19 and L.block("collision") == (70, 89)
    x_hat = n.z[:48].copy()
    rng = np.random.default_rng(6)
    rows = slice(L.r_cbf, L.r_box)
    out = []
    for _ in range(3):                              # guesses far apart, the same x_0
        z = n.z + rng.normal(scale=0.3, size=n.z.size)
        z[:48] = x_hat
        G = n.linearize(z, x_hat)
        A = n.A.tocsr()[rows]
        out.append((A.toarray(), G[rows] - A @ z))
        dz = rng.normal(size=z.size)               # exactly linear: G(z + dz) = G(z) + A dz
        np.testing.assert_allclose(n.constraints(z + dz, x_hat)[rows], G[rows] + A @ dz, rtol=1e-12, atol=1e-9)
    for A, c in out[1:]:
        np.testing.assert_array_equal(A, out[0][0])
        np.testing.assert_allclose(c, out[0][1], rtol=0, atol=1e-12)
    # the CBF rows read only v_0 and v_1
    cols = np.unique(n.A.tocsr()[rows].indices)
    assert set(cols) <= set(range(L.v(0).start, L.v(0).stop)) | set(range(L.v(1).start, L.v(1).stop))


def test_plan_carries_collision_margins_per_group_and_the_cbf(full_cbf):
    _, _, plan, _ = full_cbf
    m = plan.margins
    groups = [f"collision_{g}" for g in spheres.PAIR_GROUPS]
    assert all(np.isfinite(m[g]) for g in groups + ["cbf", "collision"])
    assert m["collision"] == pytest.approx(min(m[g] for g in groups))


def test_both_backends_solve_the_full_cbf_qp(full_cbf, osqp_exact):
    """The stagewise form (Riccati-ADMM's) has the paper form's optimum with the new rows, and the
    compiled Riccati-ADMM equals its NumPy reference on it."""
    import scipy.sparse as sp
    from services.planner.nmpc.backends.riccati import RiccatiBackend
    cfg, n, _, seen = full_cbf
    rec = seen[-1]
    conv = n.backend.conv
    D, E = conv.D, conv.E
    A = n.A.copy()
    A.data = rec.Ax.copy()
    Ds = sp.diags(D)
    d_paper = D * osqp_exact((Ds @ n.form.cost.P @ Ds).tocsc(), D * rec.q, (sp.diags(E) @ A @ Ds).tocsc(),
                             E * rec.l, E * rec.u)
    v = conv.values(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    d_st = conv.to_z(osqp_exact(*conv.to_sparse(v)))
    assert np.abs(d_st - d_paper).max() <= 1e-6 * max(1.0, np.abs(d_paper).max())
    nc = cfg.planner.nmpc
    ref = RiccatiBackend(n.lay, n.form.cost.P, n.A, n.form.box_columns, n.dt, nc.admm_iters, nc.osqp_rho,
                         nc.osqp_sigma, nc.osqp_alpha, D, E, impl="numpy")
    dbl = RiccatiBackend(n.lay, n.form.cost.P, n.A, n.form.box_columns, n.dt, nc.admm_iters, nc.osqp_rho,
                         nc.osqp_sigma, nc.osqp_alpha, D, E, single=False)
    assert n.backend.admm.single and not dbl.admm.single     # the planner's default: single
    y = np.random.default_rng(7).normal(size=conv.n_rows) * 0.01
    ref.y, dbl.y, n.backend.y = y.copy(), y.copy(), y.copy()
    d_ref, _ = ref.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    d_c, _ = dbl.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt)
    assert np.abs(d_c - d_ref).max() <= 1e-9 * max(1.0, np.abs(d_ref).max())
    d_s, _ = n.backend.solve(rec.Ax, rec.q, rec.l, rec.u, rec.dt)      # the x-update's products in float
    assert 0.0 < np.abs(d_s - d_ref).max() <= 1e-3 * max(1.0, np.abs(d_ref).max())


def test_recorder_plots_planned_distances_and_the_cbf_with_their_units():
    from services.recorder.derived import margins_by_unit, planned_distances
    full = {"collision": 0.01, "collision_foot_foot": 0.01, "collision_leg_leg": 0.05, "cbf": 2.0}
    assert planned_distances(full) == {"foot_foot planned": 0.01, "leg_leg planned": 0.05}
    assert planned_distances({"collision": 0.07}) == {"foot_plane planned": 0.07}
    g = margins_by_unit(full)
    assert g["distance"] == {"collision": 0.01, "collision_foot_foot": 0.01, "collision_leg_leg": 0.05}
    assert g["cbf"] == {"cbf": 2.0}


def test_collision_and_cbf_options_are_config_sets():
    from wbmpc.cli import build_parser
    a = build_parser().parse_args(["run", "scenarios/stand.yaml", "--collision", "full", "--cbf", "--qp", "osqp"])
    assert a.set == ["planner.nmpc.collision=full", "planner.nmpc.cbf=true", "planner.nmpc.qp_backend=osqp"]
    a = build_parser().parse_args(["run", "scenarios/stand.yaml", "--no-cbf"])
    cfg = load_stack_config(sets=tuple(a.set))
    assert cfg.planner.nmpc.cbf is False and cfg.planner.nmpc.collision == "simple"
    assert load_stack_config(sets=tuple(build_parser().parse_args(
        ["run", "x.yaml", "--collision", "full", "--cbf"]).set)).planner.nmpc.cbf is True


def test_collision_method_option_is_a_config_set_and_bad_methods_are_config_errors():
    from shared.errors import ConfigError
    from wbmpc.cli import build_parser
    a = build_parser().parse_args(["run", "x.yaml", "--collision", "full", "--collision-method", "barrier"])
    assert a.set == ["planner.nmpc.collision=full", "planner.nmpc.collision_method=barrier"]
    assert load_stack_config(sets=tuple(a.set)).planner.nmpc.collision_method == "barrier"
    assert load_stack_config().planner.nmpc.collision_method == "constraint"
    with pytest.raises(ConfigError, match="barrier"):
        load_stack_config(sets=("planner.nmpc.collision_method=penalty",))
    with pytest.raises(ConfigError, match="barrier_delta"):
        load_stack_config(sets=("planner.nmpc.barrier_delta=0",))


def test_cbf_row_scale_multiplies_the_cbf_rows_scaling_and_nothing_else(full_cbf):
    from services.planner.nmpc.solver import Nmpc
    cfg, n, _, _ = full_cbf
    L = n.lay
    scaled = Nmpc(dataclasses.replace(cfg.planner, nmpc=dataclasses.replace(cfg.planner.nmpc, cbf_row_scale=4.0)))
    E1, E4 = n.backend.conv.E, scaled.backend.conv.E
    cbf = slice(L.r_cbf, L.r_box)
    np.testing.assert_allclose(E1[cbf], n.dt * cfg.planner.nmpc.cbf_row_scale)
    np.testing.assert_allclose(E4[cbf], 4.0 * E1[cbf] / cfg.planner.nmpc.cbf_row_scale)
    rest = np.ones(len(E1), dtype=bool)
    rest[cbf] = False
    np.testing.assert_array_equal(E1[rest], E4[rest])
