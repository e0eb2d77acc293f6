"""One campaign run: a closed-loop walk in the in-process lockstep harness, as a table row.

The run is a pure function of its job (``spec.Job``: the cell's config, the seed, the command):
the robot starts standing, the constant command applies from t = 0, the plant's model gets the
cell's inertia error drawn from the seed (``services/motor_sim/model_error.py``; the planner keeps
the nominal model), and the run ends after ``duration_s`` or at the fall (``State.fell``: the
plant's torso height or tilt out of bounds, ``motor_sim.fall_height`` / ``fall_tilt``).

Self-collision, the simple model (the planner's constraint, ``planner.nmpc.collision: simple``):
the signed distance of the right heel and toe (contact sites) to the plane of the left foot's inner
side (through the left foot's frame, normal -y of that frame), at least
``planner.nmpc.foot_distance_min``. It is measured on every plant state (1 kHz) with the nominal
kinematics (the inertia error leaves the kinematics alone); the run self-collides when the margin
(distance - minimum) goes below ``-collision_tolerance_m``. Success = no fall and no self-collision.

Columns of the row: ``OUTCOME`` are the run's result, identical on any machine and in any order;
``MEASURED`` are costs measured while it ran (wall and CPU time, the planner's tick times, where).
"""
from __future__ import annotations

import os
import socket
import time

import mujoco
import numpy as np

from shared.messages import Plan, State, VelocityCommand
from shared.robot import MODEL_PATH
from wbmpc.campaign.spec import FACTORS, Job

#: the columns that are the run's result (the same whatever the machine, its load or the order)
OUTCOME = ("index", "run_id", "cell", "replicate", "seed", *FACTORS, "vx", "vy", "wz", "height",
           "duration_s", "success", "fell", "fall_time_s", "self_collision", "collision_time_s",
           "collision_margin_min_m", "sim_time_s", "plans", "line_search_rejected", "nmpc_resets",
           "vx_mean", "vy_mean", "wz_mean",
           "plant_mass_kg", "error")
#: the columns measured while the run ran
MEASURED = ("wall_s", "cpu_s", "setup_s", "plan_ms_median", "plan_ms_p90", "worker")


class FootDistance:
    """The simple self-collision model on MuJoCo states: the right heel's and toe's signed distance
    to the plane of the left foot's inner side [m] (``planner.nmpc.collision: simple``)."""

    def __init__(self):
        self.m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.d = mujoco.MjData(self.m)
        site = lambda n: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, n)   # noqa: E731
        self._sites = [site("right_heel"), site("right_toe")]
        self._foot = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "left_foot")

    def __call__(self, qpos: np.ndarray) -> float:
        """The smaller of the two distances at MuJoCo ``qpos`` [m]."""
        self.d.qpos[:] = qpos
        mujoco.mj_kinematics(self.m, self.d)
        n = -self.d.xmat[self._foot].reshape(3, 3)[:, 1]
        p = self.d.xpos[self._foot]
        return float(min(np.dot(self.d.site_xpos[s] - p, n) for s in self._sites))


class _Fell(Exception):
    """Ends a run at the fall (nothing after it changes the row)."""


def run_job(job: Job, make_planner=None, nmpc_of=None) -> dict:
    """The row of one run. ``make_planner``: the harness's planner factory (a worker's, reusing its
    loaded NMPC; None: a new planner); ``nmpc_of()``: the NMPC the run used (for its counters)."""
    from services.motor_sim.model_error import inertia_draws, randomize_inertia
    from wbmpc.harness import run_inproc
    from wbmpc.summary import heading_velocities

    cfg = job.config
    vx, vy, wz, height = job.command
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=vy, wz=wz, height=height)
    fraction = job.factors["inertia_pct"] / 100.0
    d_min = cfg.planner.nmpc.foot_distance_min
    feet = FootDistance()
    ts, qs, vs, plan_ms = [], [], [], []
    out = {"fell_ns": None, "coll_ns": None, "margin": np.inf, "mass": None}

    def on_plant(plant) -> None:
        draws = inertia_draws(plant.m.nbody, np.random.default_rng([job.seed, 1]))
        out["mass"] = plant.change_model(lambda m: randomize_inertia(m, fraction, draws))["mass_kg"]

    def on_message(msg) -> None:
        if isinstance(msg, Plan):
            plan_ms.append(msg.timing_ms.get("total", 0.0))
            return
        if not isinstance(msg, State):
            return
        ts.append(msg.t_ns)
        qs.append(np.array(msg.q, dtype=float))
        vs.append(np.array(msg.v, dtype=float))
        margin = feet(msg.q) - d_min
        if margin < out["margin"]:
            out["margin"] = margin
        if out["coll_ns"] is None and margin < -job.collision_tolerance_m:
            out["coll_ns"] = msg.t_ns
        if msg.fell:
            out["fell_ns"] = msg.t_ns
            raise _Fell

    t_wall, t_cpu = time.monotonic(), time.process_time()
    error = ""
    try:
        run_inproc(cfg, ((0.0, cmd),), job.duration_s, on_message=on_message,
                           make_planner=make_planner, on_plant=on_plant, wire=False)
    except _Fell:
        pass
    except Exception as e:          # a failed run is a row too (the campaign goes on; status counts them)
        error = f"{type(e).__name__}: {e}"
    wall, cpu = time.monotonic() - t_wall, time.process_time() - t_cpu
    nmpc = nmpc_of() if nmpc_of is not None else None
    stats = getattr(nmpc, "stats", {}) if nmpc is not None else {}
    fell = out["fell_ns"] is not None
    coll = out["coll_ns"] is not None
    row = {k: None for k in OUTCOME + MEASURED}
    row.update({"index": job.index, "run_id": job.run_id, "cell": job.cell, "replicate": job.replicate,
                "seed": job.seed, **job.factors, "vx": vx, "vy": vy, "wz": wz, "height": height,
                "duration_s": job.duration_s, "success": not (fell or coll or error), "fell": fell,
                "fall_time_s": out["fell_ns"] * 1e-9 if fell else None, "self_collision": coll,
                "collision_time_s": out["coll_ns"] * 1e-9 if coll else None,
                "collision_margin_min_m": float(out["margin"]) if np.isfinite(out["margin"]) else None,
                "sim_time_s": ts[-1] * 1e-9 if ts else 0.0, "plans": len(plan_ms),
                "line_search_rejected": stats.get("line_search_rejected"), "nmpc_resets": stats.get("resets"),
                "plant_mass_kg": out["mass"], "error": error,
                "wall_s": wall, "cpu_s": cpu,
                "plan_ms_median": float(np.median(plan_ms)) if plan_ms else None,
                "plan_ms_p90": float(np.percentile(plan_ms, 90)) if plan_ms else None,
                "worker": f"{socket.gethostname()}:{os.getpid()}"})
    if len(ts) > 1:
        t = np.array(ts, dtype=np.int64)
        half = t >= t[-1] // 2
        hv = heading_velocities(np.array(qs)[half], np.array(vs)[half]).mean(axis=0)
        row.update({"vx_mean": float(hv[0]), "vy_mean": float(hv[1]), "wz_mean": float(hv[2])})
    return row
