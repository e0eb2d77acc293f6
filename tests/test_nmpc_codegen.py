"""Generated derivatives: cache keyed by the formulation, compiled code equals CasADi, Jacobians equal finite differences."""
import casadi as ca
import numpy as np
import pytest

from shared.config import load_stack_config
from shared.robot.stance import nominal_qpos
from shared.robot.conventions import mujoco_to_planner
from services.planner.nmpc import codegen
from services.planner.nmpc.formulation import N_STAGE_IN, N_STAGE_PAR, STAGE_ROWS, Formulation
from services.planner.nmpc.model import CasadiRobot, default_robot


def _fn(scale):
    x = ca.SX.sym("x", 3)
    y = ca.vertcat(scale * x[0] * x[1], ca.sin(x[2]))
    return ca.Function("toy", [x], [y, ca.jacobian(y, x)])


def test_cache_is_keyed_by_the_generated_code(tmp_path, monkeypatch):
    monkeypatch.setenv("WBMPC_CACHE", str(tmp_path))
    fns, secs = codegen.load([_fn(2.0)], "toy")
    assert secs > 0 and len(list(tmp_path.glob("toy-*.so"))) == 1
    fns2, secs2 = codegen.load([_fn(2.0)], "toy")          # same formulation: reused, not rebuilt
    assert secs2 == 0.0 and len(list(tmp_path.glob("toy-*.so"))) == 1
    _, secs3 = codegen.load([_fn(3.0)], "toy")             # another formulation: a new library
    assert secs3 > 0 and len(list(tmp_path.glob("toy-*.so"))) == 2
    f = fns2["toy"]
    f.inputs[0][:] = [0.5, -2.0, 0.3]
    f()
    np.testing.assert_allclose(f.outputs[0], [2.0 * 0.5 * -2.0, np.sin(0.3)], atol=1e-15)


def test_cache_is_keyed_by_the_cpu(tmp_path, monkeypatch):
    """The code is built for the machine's CPU (-march=native): a cache from another CPU is not reused."""
    monkeypatch.setenv("WBMPC_CACHE", str(tmp_path))
    assert "-march=native" in codegen.CFLAGS
    codegen.load([_fn(7.0)], "toy_cpu")
    _, again = codegen.load([_fn(7.0)], "toy_cpu")
    monkeypatch.setattr(codegen, "cpu_tag", lambda: "another cpu")
    _, other = codegen.load([_fn(7.0)], "toy_cpu")
    assert again == 0.0 and other > 0 and len(list(tmp_path.glob("toy_cpu-*.so"))) == 2


def test_build_leaves_the_working_directory_alone(tmp_path, monkeypatch):
    """Generating the C source never changes the process's working directory (other threads rely on it)."""
    import os

    def no_chdir(path):
        raise AssertionError(f"codegen changed the working directory to {path}")
    monkeypatch.setenv("WBMPC_CACHE", str(tmp_path))
    monkeypatch.setattr(os, "chdir", no_chdir)
    cwd = os.getcwd()
    fns, _ = codegen.load([_fn(5.0)], "toy_cwd")
    assert os.getcwd() == cwd and list(tmp_path.glob("toy_cwd-*.so"))
    fns["toy"].inputs[0][:] = [1.0, 1.0, 0.0]
    fns["toy"]()
    np.testing.assert_allclose(fns["toy"].outputs[0], [5.0, 0.0], atol=1e-15)


def test_the_same_functions_again_find_their_library_without_generating_it(tmp_path, monkeypatch):
    """In one process the same Function objects load their library without generating the C source
    again (the generator runs once); a library deleted from the cache meanwhile is built again."""
    monkeypatch.setenv("WBMPC_CACHE", str(tmp_path))
    made = []
    real = codegen.ca.CodeGenerator

    def counting(*a, **k):
        made.append(a[0])
        return real(*a, **k)
    monkeypatch.setattr(codegen.ca, "CodeGenerator", counting)
    f = _fn(11.0)
    fns, secs = codegen.load([f], "toy_seen")
    fns2, secs2 = codegen.load([f], "toy_seen")
    assert secs > 0 and secs2 == 0.0 and made == ["toy_seen.c"]
    fns2["toy"].inputs[0][:] = [1.0, 2.0, 0.0]
    fns2["toy"]()
    np.testing.assert_allclose(fns2["toy"].outputs[0], [22.0, 0.0], atol=1e-15)
    assert fns2["toy"].inputs[0] is not fns["toy"].inputs[0]      # each load has its own buffers
    for so in tmp_path.glob("toy_seen-*.so"):
        so.unlink()
    _, secs3 = codegen.load([f], "toy_seen")
    assert secs3 > 0 and len(made) == 2 and len(list(tmp_path.glob("toy_seen-*.so"))) == 1


def test_formulations_of_one_configuration_share_the_robot_and_the_functions():
    """The symbolic robot and the formulation's Functions are built once per process and set of
    arguments (they are immutable): two formulations of one configuration hold the same objects,
    another collision model its own."""
    cfg = load_stack_config()
    nc = cfg.planner.nmpc
    n = int(round(cfg.planner.horizon_s / cfg.planner.dt_s))
    assert default_robot() is default_robot()
    a = Formulation(default_robot(), nc, n)
    b = Formulation(default_robot(), nc, n)
    assert all(x is y for x, y in zip(a.functions, b.functions)) and len(a.functions) == 4
    assert a.stage_j is b.stage_j and a.lower is not b.lower     # the numeric data stay per formulation
    import dataclasses
    full = Formulation(default_robot(), dataclasses.replace(nc, collision="full"), n)
    assert full.stage_j is not a.stage_j
    assert full.stage_j.size1_out(0) != a.stage_j.size1_out(0)


@pytest.fixture(scope="module")
def form():
    cfg = load_stack_config()
    n = int(round(cfg.planner.horizon_s / cfg.planner.dt_s))
    return cfg, Formulation(CasadiRobot(), cfg.planner.nmpc, n)


def _stage_point(cfg, seed):
    rng = np.random.default_rng(seed)
    q, v = mujoco_to_planner(nominal_qpos(cfg.planner.stance), np.zeros(24))
    q0 = q + rng.normal(0, 0.05, 24)
    v0 = rng.normal(0, 0.3, 24)
    q1 = q0 + rng.normal(0, 0.02, 24)
    v1 = v0 + rng.normal(0, 0.3, 24)
    F = rng.normal(0, 30, 12)
    w = np.concatenate([q0, v0, q1, v1, F])
    p = np.concatenate([[0.025], rng.integers(0, 2, 4), rng.uniform(0, 0.05, 4), rng.integers(0, 2, 4), [0.7]])
    assert len(w) == N_STAGE_IN and len(p) == N_STAGE_PAR
    return w, p


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stage_jacobian_equals_finite_differences(form, seed):
    cfg, f = form
    w, p = _stage_point(cfg, seed)
    g, J = f.stage_j(w, p)
    g, J = np.array(g).ravel(), np.array(ca.densify(J))
    np.testing.assert_allclose(g, np.array(f.stage_g(w, p)).ravel(), atol=1e-12)
    assert J.shape == (STAGE_ROWS, N_STAGE_IN)
    h = 1e-6
    fd = np.zeros_like(J)
    for i in range(N_STAGE_IN):
        e = np.zeros(N_STAGE_IN)
        e[i] = h
        fd[:, i] = (np.array(f.stage_g(w + e, p)).ravel() - np.array(f.stage_g(w - e, p)).ravel()) / (2 * h)
    np.testing.assert_allclose(J, fd, atol=1e-5 * (1 + np.abs(J).max()))


def test_compiled_functions_equal_casadi(form):
    """The generated C of the mapped stage function (the planner's own library, from the cache)
    gives the CasADi VM's values to 1e-12."""
    cfg, f = form
    n = f.lay.n
    fns, _ = codegen.load(f.functions, f"nmpc_N{n}")
    c = fns["stage_j_map"]
    W = np.stack([_stage_point(cfg, s)[0] for s in range(n)])
    P = np.stack([_stage_point(cfg, s)[1] for s in range(n)])
    c.inputs[0][:] = W.ravel()
    c.inputs[1][:] = P.ravel()
    c()
    g_ref, J_ref = f.functions[1](W.T, P.T)
    np.testing.assert_allclose(c.outputs[0], np.array(g_ref).ravel(order="F"), atol=1e-12)
    np.testing.assert_allclose(c.outputs[1], np.array(ca.DM(J_ref).nonzeros()), atol=1e-12)
    rows, cols = c.sparsity_out(1)
    dense = np.zeros((STAGE_ROWS, n * N_STAGE_IN))
    dense[rows, cols] = c.outputs[1]
    np.testing.assert_allclose(dense, np.array(ca.densify(J_ref)), atol=1e-12)
