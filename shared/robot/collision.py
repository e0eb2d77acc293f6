"""The full self-collision model (paper Fig. 2b): spheres on the links and the pairs checked (pure).

Each sphere is a MuJoCo site ``coll_<name>`` of ``humanoid.xml`` (its ``size`` is the radius), so
the plant measures the same distances as the planner (which reads the site placements as Pinocchio
frames); ``tests/test_collision.py`` holds ``SPHERES`` equal to the model file. The signed distance
of a pair (a, b) is h = |p_a - p_b| - r_a - r_b (>= 0: apart).

Spheres (per side): toe and heel of the foot (r 2.5 cm: the foot is 4 cm wide), the shin (middle of
the lower leg) and the knee, the thigh (middle of the upper leg), the elbow and the hand; one for
the torso. 19 pairs in four groups (the margins are reported per group):

- ``foot_foot`` (4): left toe / heel against right toe / heel (what the simple model's plane does);
- ``foot_leg`` (4): each foot's toe and heel against the other leg's shin (crossed-leg steps);
- ``leg_leg`` (5): shin-shin, knee-knee, each knee against the other shin, thigh-thigh;
- ``arm_body`` (6): each hand against the torso and its own thigh, each elbow against the torso.
"""
from __future__ import annotations

import numpy as np

from shared.errors import ModelError

#: sphere name -> (body, position in the body frame [m], radius [m]); site name "coll_" + name
SPHERES: dict[str, tuple[str, tuple[float, float, float], float]] = {}
for _s in ("left", "right"):
    SPHERES[f"{_s}_toe"] = (f"{_s}_foot", (0.075, 0.0, -0.02), 0.025)
    SPHERES[f"{_s}_heel"] = (f"{_s}_foot", (-0.04, 0.0, -0.02), 0.025)
    SPHERES[f"{_s}_shin"] = (f"{_s}_lower_leg", (0.0, 0.0, -0.14), 0.04)
    SPHERES[f"{_s}_knee"] = (f"{_s}_lower_leg", (0.0, 0.0, 0.0), 0.045)
    SPHERES[f"{_s}_thigh"] = (f"{_s}_upper_leg", (-0.0065, 0.0, -0.125), 0.05)
    SPHERES[f"{_s}_elbow"] = (f"{_s}_lower_arm", (0.0, 0.0, 0.0), 0.035)
    SPHERES[f"{_s}_hand"] = (f"{_s}_lower_arm", (0.0, 0.0, -0.25), 0.035)
SPHERES["torso"] = ("base", (0.023, 0.0, 0.12), 0.15)

#: group -> pairs (a, b) of sphere names
PAIR_GROUPS: dict[str, tuple[tuple[str, str], ...]] = {
    "foot_foot": (("left_toe", "right_toe"), ("left_heel", "right_heel"),
                  ("left_toe", "right_heel"), ("left_heel", "right_toe")),
    "foot_leg": (("left_toe", "right_shin"), ("left_heel", "right_shin"),
                 ("right_toe", "left_shin"), ("right_heel", "left_shin")),
    "leg_leg": (("left_shin", "right_shin"), ("left_knee", "right_knee"),
                ("left_knee", "right_shin"), ("right_knee", "left_shin"), ("left_thigh", "right_thigh")),
    "arm_body": (("left_hand", "torso"), ("right_hand", "torso"), ("left_hand", "left_thigh"),
                 ("right_hand", "right_thigh"), ("left_elbow", "torso"), ("right_elbow", "torso")),
}
PAIRS: tuple[tuple[str, str], ...] = tuple(p for g in PAIR_GROUPS.values() for p in g)
#: the group of every pair, in PAIRS order
PAIR_GROUP_OF: tuple[str, ...] = tuple(g for g, ps in PAIR_GROUPS.items() for _ in ps)
N_PAIRS = len(PAIRS)
assert N_PAIRS == 19


def site(name: str) -> str:
    """The MuJoCo site (and Pinocchio frame) of sphere ``name``."""
    return "coll_" + name


def radius(name: str) -> float:
    return SPHERES[name][2]


# ------------------------------------------------------------------------------------ in MuJoCo
#: what the plant measures: the sphere groups, and ``foot_plane``: the simple model's distance
#: (the right foot's heel and toe to the plane of the left foot's inner side, as the planner's
#: simple rows before their minimum is subtracted)
MEASURED_GROUPS: tuple[str, ...] = tuple(PAIR_GROUPS) + ("foot_plane",)


class SiteDistances:
    """The signed distances of the sphere pairs and the simple model's foot-plane distance from a
    MuJoCo model's site positions (``d.site_xpos``/``d.xmat`` after kinematics).

    :meth:`values` (the plant's, every I/O tick) is one call of the compiled ``wbmpc_native.SiteDistances``
    when that module is installed (``native=None``: if it is; True: required; False: never), else
    :meth:`values_numpy`, the reference it is held equal to (tests/test_collision.py): 12 NumPy calls,
    18.8 against 3.8 us a tick here (in process, at a slow moment of the machine)."""

    def __init__(self, m, native: bool | None = None):
        import mujoco
        sid = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site(n)) for n in SPHERES}
        missing = [n for n, i in sid.items() if i < 0]
        if missing:
            raise ModelError(f"the model has no collision sites for {missing}")
        self.a = np.array([sid[a] for a, _ in PAIRS])
        self.b = np.array([sid[b] for _, b in PAIRS])
        self.r = np.array([m.site_size[sid[a], 0] + m.site_size[sid[b], 0] for a, b in PAIRS])
        self.groups = {g: np.array([i for i, x in enumerate(PAIR_GROUP_OF) if x == g]) for g in PAIR_GROUPS}
        self.right = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c) for c in ("right_heel", "right_toe")])
        self.left_foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "left_foot")

        starts = np.cumsum([0] + [len(v) for v in PAIR_GROUPS.values()])[:-1]
        self._starts = starts                         # PAIRS are ordered by group
        self._ab = np.concatenate([self.a, self.b])
        self._native = None
        if native is not False:
            try:
                import wbmpc_native
                self._native = wbmpc_native.SiteDistances(
                    self.a.astype(np.int64), self.b.astype(np.int64), self.r, starts.astype(np.int64),
                    self.right.astype(np.int64), int(self.left_foot), int(m.nsite), int(m.nbody))
            except (ImportError, AttributeError):
                if native:
                    raise ModelError("the compiled site distances (wbmpc_native.SiteDistances) are not "
                                     "installed: pip install ./native") from None

    @property
    def native(self) -> bool:
        """Whether :meth:`values` runs compiled."""
        return self._native is not None

    def pairs(self, d) -> np.ndarray:
        """(19,) h of every pair [m]."""
        x = d.site_xpos[self._ab]
        n = len(self.a)
        return np.sqrt(np.einsum("ij,ij->i", x[:n] - x[n:], x[:n] - x[n:])) - self.r

    def foot_plane(self, d) -> float:
        """The simple model's distance: min over the right heel and toe of (p - p_lf) . (-y_lf) [m]."""
        lf = self.left_foot
        n = -d.xmat[lf, 1::3]                        # the left foot's y axis (column 1 of R)
        return float(np.min((d.site_xpos[self.right] - d.xpos[lf]) @ n))

    def values(self, d) -> np.ndarray:
        """(len(MEASURED_GROUPS),) the smallest distance per group, in that order [m]."""
        if self._native is not None:
            return self._native.values(d.site_xpos, d.xpos, d.xmat)
        return self.values_numpy(d)

    def values_numpy(self, d) -> np.ndarray:
        """:meth:`values` in NumPy."""
        out = np.empty(len(MEASURED_GROUPS))
        out[:-1] = np.minimum.reduceat(self.pairs(d), self._starts)
        out[-1] = self.foot_plane(d)
        return out

    def by_group(self, d) -> dict[str, float]:
        """The smallest distance per group of ``MEASURED_GROUPS`` [m]."""
        return dict(zip(MEASURED_GROUPS, self.values(d).tolist()))


class ViolationMonitor:
    """Per group: the current distance, and the violations (distance < 0) as depth and duration:
    the deepest [m], the time violated in all [s], the number of violations and the longest [s]."""

    def __init__(self, groups: tuple[str, ...] = MEASURED_GROUPS):
        self.groups = tuple(groups)
        n = len(self.groups)
        self.current = np.full(n, np.inf)
        self.worst = np.zeros(n)
        self.violated_s = np.zeros(n)
        self.count = np.zeros(n, dtype=np.int64)
        self.longest_s = np.zeros(n)
        self._run_s = np.zeros(n)

    def update(self, dist, dt_s: float) -> None:
        """``dist``: the distances per group, an array in ``groups`` order or a {group: m} dict."""
        h = np.array([dist[g] for g in self.groups]) if isinstance(dist, dict) else np.asarray(dist, float)
        self.current[:] = h
        bad = h < 0.0
        if not bad.any():            # (the plant's every tick: nothing else to do while apart)
            self._run_s[:] = 0.0
            return
        self.count += bad & (self._run_s == 0.0)
        self._run_s = np.where(bad, self._run_s + dt_s, 0.0)
        self.violated_s += bad * dt_s
        np.maximum(self.worst, np.where(bad, -h, 0.0), out=self.worst)
        np.maximum(self.longest_s, self._run_s, out=self.longest_s)

    def figures(self) -> dict[str, float]:
        """Diag-ready: ``collision_<group>_m`` (now), ``_depth_max_m``, ``_violated_s``, ``_violations``,
        ``_longest_s``."""
        out: dict[str, float] = {}
        for i, g in enumerate(self.groups):
            c = float(self.current[i])
            out[f"collision_{g}_m"] = c if np.isfinite(c) else -1.0
            out[f"collision_{g}_depth_max_m"] = float(self.worst[i])
            out[f"collision_{g}_violated_s"] = float(self.violated_s[i])
            out[f"collision_{g}_violations"] = int(self.count[i])
            out[f"collision_{g}_longest_s"] = float(self.longest_s[i])
        return out
