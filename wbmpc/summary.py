"""Run trace and its JSON summary (numpy; MuJoCo kinematics for the self-collision distances), shared by
the in-process and the Zenoh runs."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.errors import WbmpcError
from shared.robot.conventions import heading_velocity


@dataclass
class Trace:
    """What a closed-loop run produced, sample by sample (1 kHz states)."""

    t_ns: list = field(default_factory=list)
    qpos: list = field(default_factory=list)
    qvel: list = field(default_factory=list)
    fell: bool = False
    plan_t0_ns: list = field(default_factory=list)
    plan_total_ms: list = field(default_factory=list)
    plan_backends: dict = field(default_factory=dict)     #: QP backend -> plans
    fallback_ticks: int = 0
    hold_ticks: int = 0                                    #: setpoints with a stance-hold share
    hold_steps: int = 0                                    #: capture steps of the stance hold
    ticks_covered: int = 0                                 #: plant ticks the interpolator sent a setpoint for
    sp_tau: list = field(default_factory=list)            #: in process: tau_ff of every setpoint
    sp_mode: list = field(default_factory=list)           #: in process: plan|blend|hold|damping
    realtime_factor: float = 0.0
    bad_dropped: int = 0
    extra: dict = field(default_factory=dict)

    def add_plan(self, plan) -> None:
        self.plan_t0_ns.append(plan.t_ns)
        self.plan_total_ms.append(plan.timing_ms.get("total", 0.0))
        self.plan_backends[plan.backend] = self.plan_backends.get(plan.backend, 0) + 1

    def add_setpoint(self, sp, mode: str) -> None:
        self.sp_tau.append(np.array(sp.tau_ff, dtype=float))
        self.sp_mode.append(mode)

    def add_state(self, t_ns: int, qpos: np.ndarray, qvel: np.ndarray, fell: bool) -> None:
        self.t_ns.append(int(t_ns))
        self.qpos.append(np.array(qpos, dtype=float))
        self.qvel.append(np.array(qvel, dtype=float))
        self.fell = self.fell or bool(fell)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.t_ns, dtype=np.int64), np.array(self.qpos).reshape(-1, 25),
                np.array(self.qvel).reshape(-1, 24))


def heading_velocities(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """(T, 3) base (v_x, v_y) in the heading (yaw) frame [m/s] and world yaw rate w_z [rad/s]."""
    return np.array([heading_velocity(q, v) for q, v in zip(qpos, qvel)]).reshape(-1, 3)


def collision_summary(t_ns: np.ndarray, qpos: np.ndarray) -> dict:
    """Per measured group (``shared.robot.collision``): the smallest plant distance [m] over the
    run, the deepest violation [m], the time violated [s] and the violations, from the collision
    sites at every state."""
    import mujoco

    from shared.robot import MODEL_PATH
    from shared.robot.collision import SiteDistances, ViolationMonitor
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    sd, mon = SiteDistances(m), ViolationMonitor()
    lo: dict[str, float] = {}
    dt = np.diff(t_ns, prepend=t_ns[0]) * 1e-9
    for q, step in zip(qpos, dt):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        h = sd.by_group(d)
        mon.update(h, float(step))
        for g, x in h.items():
            lo[g] = min(lo.get(g, np.inf), x)
    f = mon.figures()
    return {g: {"min_m": float(lo[g]), "depth_max_m": f[f"collision_{g}_depth_max_m"],
                "violated_s": f[f"collision_{g}_violated_s"], "violations": f[f"collision_{g}_violations"]}
            for g in mon.groups}


def summarize(trace: Trace) -> dict:
    """The JSON summary of a run (keys documented in the README)."""
    t, qpos, qvel = trace.arrays()
    if len(t) == 0:
        raise WbmpcError("empty trace: no state was received (nothing to summarise)")
    h = qpos[:, 2]
    half = t >= t[0] + (t[-1] - t[0]) / 2
    vel = heading_velocities(qpos[half], qvel[half])
    t0 = np.array(trace.plan_t0_ns, dtype=np.int64)
    tot = np.array(trace.plan_total_ms, dtype=float)
    rate = float((len(t0) - 1) / ((t0[-1] - t0[0]) * 1e-9)) if len(t0) > 1 and t0[-1] > t0[0] else 0.0
    span = float((t[-1] - t[0]) * 1e-9)
    ticks_hz = trace.ticks_covered / span if span > 0 else 0.0      # per simulated second
    return {
        "fell": bool(trace.fell),
        "duration_s": span,
        "torso_height_m": {"min": float(h.min()), "mean": float(h.mean()), "final": float(h[-1])},
        "base_velocity": {"vx": float(vel[:, 0].mean()), "vy": float(vel[:, 1].mean()),
                          "wz": float(vel[:, 2].mean())},
        "planner": {"plans": int(len(t0)), "rate_hz": rate,
                    "backend": "+".join(sorted(trace.plan_backends)), "backends": dict(trace.plan_backends),
                    "total_ms": {"median": float(np.median(tot)) if len(tot) else 0.0,
                                 "p90": float(np.percentile(tot, 90)) if len(tot) else 0.0}},
        "interpolator": {"fallback_ticks": int(trace.fallback_ticks), "hold_ticks": int(trace.hold_ticks),
                         "hold_steps": int(trace.hold_steps),
                         "ticks_per_s": ticks_hz},
        "motor_sim": {"realtime_factor": float(trace.realtime_factor)},
        "messages": {"bad_dropped": int(trace.bad_dropped)},
        "collision": collision_summary(t, qpos),
        **trace.extra,
    }
