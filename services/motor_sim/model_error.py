"""Model error of the plant: inertia randomisation of its MuJoCo model (pure: MuJoCo and numpy).

The planner keeps the nominal model; only the plant's copy is changed, so the NMPC plans with a
model that is wrong by the given fraction (paper section III: +-10..40 % on the mass, the centre of
mass and the inertia of each link).

For every body of the robot (every body but the world), in body order, five numbers u are drawn
uniformly in [-1, 1] from the generator: one for the mass, three for the centre of mass (its
offset in the body frame, per axis), one for the rotational inertia. Then

- mass ``* (1 + f u_m)``;
- centre of mass offset ``* (1 + f u_c)`` per axis (a zero component stays zero);
- the principal moments of inertia ``* (1 + f u_I)``, one factor per link: independent factors per
  axis would break the triangle inequality of slender links (the lower leg's moments are 2.9e-3,
  2.9e-3, 2.4e-4 kg m^2) at +-40 %.

The draws depend only on the generator, so the same seed perturbs every fraction in the same
directions (+-10 % and +-40 % differ only in size): runs at different levels are paired.
"""
from __future__ import annotations

import mujoco
import numpy as np

from shared.errors import WbmpcError

DRAWS_PER_BODY = 5


def inertia_draws(nbody: int, rng: np.random.Generator) -> np.ndarray:
    """(nbody - 1, 5) uniform draws in [-1, 1], one row per body after the world."""
    return rng.uniform(-1.0, 1.0, size=(nbody - 1, DRAWS_PER_BODY))


def randomize_inertia(m: mujoco.MjModel, fraction: float, draws: np.ndarray) -> dict:
    """Scale ``m``'s body masses, centres of mass and inertias in place by ``1 + fraction u``
    (``draws`` from :func:`inertia_draws`); returns the total mass before and after [kg]."""
    if not (0.0 <= fraction < 1.0):
        raise WbmpcError(f"inertia randomisation {fraction!r}: the fraction must be in [0, 1)")
    draws = np.asarray(draws, dtype=float)
    if draws.shape != (m.nbody - 1, DRAWS_PER_BODY):
        raise WbmpcError(f"inertia randomisation: {draws.shape} draws for {m.nbody - 1} bodies; "
                         f"need ({m.nbody - 1}, {DRAWS_PER_BODY})")
    before = float(m.body_mass.sum())
    f = 1.0 + fraction * draws
    m.body_mass[1:] *= f[:, 0]
    m.body_ipos[1:] *= f[:, 1:4]
    m.body_inertia[1:] *= f[:, 4:5]
    return {"mass_nominal_kg": before, "mass_kg": float(m.body_mass.sum())}
