"""Self-collision distances h(q) >= 0 of the NMPC (paper II-B5, eq. (10)) and the terms of the
control barrier function at the first interval (II-B6, eq. (11)); CasADi SX, pure.

Two models (``planner.nmpc.collision``):

- ``simple`` (Fig. 2a): the right foot's heel and toe against the plane of the left foot's inner
  side, h = (p_c - p_lf) . n - d_min (2 rows);
- ``full`` (Fig. 2b): the 19 sphere pairs of ``shared.robot.collision``,
  h = |p_a - p_b| - r_a - r_b (19 rows), the sphere centres being the model's ``coll_*`` sites.

The CBF terms (``cbf_function``) at a state (q, v), with q_dot = B(Theta) v (planner velocity):
h (m,), J_h = dh/dq B (m, nv) so that h_dot = J_h v, and J_h_dot v = d(J_h v)/dq q_dot (m,), so
that h_ddot = J_h v_dot + J_h_dot v. The CBF row (11) at k = 0,
J_h v_dot + J_h_dot v + (alpha_1 + alpha_2) J_h v + alpha_1 alpha_2 h >= 0, is built from these
evaluated at the measured (or predicted) state x_0 only, so it is linear in the decision variables
(v_dot = (v_1 - v_0) / dt_0).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from shared.errors import ConfigError
from shared.robot import collision as spheres
from shared.robot.layout import CONTACTS
from services.planner.nmpc.model import CasadiRobot

MODELS = ("simple", "full")
SIMPLE_ROWS = ("right_heel", "right_toe")


def n_rows(model: str) -> int:
    if model == "simple":
        return len(SIMPLE_ROWS)
    if model == "full":
        return spheres.N_PAIRS
    raise ConfigError(f"planner.nmpc.collision {model!r}: valid models {', '.join(MODELS)}")


def row_groups(model: str) -> tuple[str, ...]:
    """The margin group of every row: ``foot_plane`` (simple) or the sphere pair groups (full)."""
    return ("foot_plane",) * len(SIMPLE_ROWS) if model == "simple" else spheres.PAIR_GROUP_OF


def simple_distances(robot: CasadiRobot, q, P, foot_distance_min: float):
    """The simple model's rows at q given the contact positions ``P`` (3, 4) at q."""
    p_lf, R_lf = robot.fk_frame("left_foot")(q)
    n = -R_lf[:, 1]                                       # the left foot's inner side (towards the right)
    return ca.vertcat(*[ca.dot(P[:, CONTACTS.index(c)] - p_lf, n) - foot_distance_min
                        for c in SIMPLE_ROWS])


def sphere_distances(robot: CasadiRobot, q):
    """The 19 sphere-pair signed distances at q (m)."""
    names = tuple(spheres.SPHERES)
    P = robot.frame_positions(tuple(spheres.site(n) for n in names))(q)
    rows = []
    for a, b in spheres.PAIRS:
        d = P[:, names.index(a)] - P[:, names.index(b)]
        rows.append(ca.sqrt(ca.dot(d, d)) - spheres.radius(a) - spheres.radius(b))
    return ca.vertcat(*rows)


def distances(robot: CasadiRobot, q, model: str, foot_distance_min: float, P=None):
    """h(q) of ``model``; ``P``: the contact positions at q when already built (simple model)."""
    if model == "simple":
        return simple_distances(robot, q, robot.contact_positions(q) if P is None else P, foot_distance_min)
    if model == "full":
        return sphere_distances(robot, q)
    raise ConfigError(f"planner.nmpc.collision {model!r}: valid models {', '.join(MODELS)}")


def distance_function(robot: CasadiRobot, model: str, foot_distance_min: float) -> ca.Function:
    """Function q -> h (m,) and dh/dq (m, nq)."""
    q = ca.SX.sym("q", robot.nq)
    h = distances(robot, q, model, foot_distance_min)
    return ca.Function("collision_h", [q], [h, ca.jacobian(h, q)], ["q"], ["h", "dh_dq"], {"cse": True})


def cbf_function(robot: CasadiRobot, model: str, foot_distance_min: float) -> ca.Function:
    """Function (q, v) -> (h (m,), J_h (m, nv), J_h_dot v (m,)): see the module doc."""
    q = ca.SX.sym("q", robot.nq)
    v = ca.SX.sym("v", robot.nv)
    h = distances(robot, q, model, foot_distance_min)
    B = robot.B(q[3:6])
    J = ca.mtimes(ca.jacobian(h, q), B)
    hdot = ca.mtimes(J, v)
    jdot_v = ca.jtimes(hdot, q, ca.mtimes(B, v))        # directional derivative (forward mode)
    return ca.Function("cbf_terms", [q, v], [h, J, jdot_v], ["q", "v"], ["h", "J_h", "J_h_dot_v"],
                       {"cse": True})


def cbf_row(h: np.ndarray, J: np.ndarray, jdot_v: np.ndarray, dt0: float, alpha1: float,
            alpha2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The CBF rows (11) as c + A_v0 v_0 + A_v1 v_1 >= 0 with v_dot = (v_1 - v_0) / dt0, from the
    terms at the measured state: returns (A_v0 (m, nv), A_v1 (m, nv), c (m,))."""
    A_v1 = J / dt0
    A_v0 = J * (alpha1 + alpha2 - 1.0 / dt0)
    # a row violated at the measured state (h < 0) is held where it is (the NMPC's bounds of that
    # row are widened to h0, ``Nmpc._relax_bounds``): its barrier is taken from h - h0 = 0, h_ddot + (alpha_1 + alpha_2) h_dot >= 0, which the stance
    # (h constant) satisfies, instead of h_ddot >= -alpha_1 alpha_2 h > 0, which it cannot
    c = jdot_v + alpha1 * alpha2 * np.maximum(h, 0.0)
    return A_v0, A_v1, c
