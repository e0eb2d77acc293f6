"""A reference figure of the machine's speed, printed next to the benchmarks' figures.

The benchmarks' timings move with the host (a shared machine: the same build's planner tick
measured 6.5 and 10 ms a few minutes apart). ``physics_step_us`` times one fixed piece of work in
the same command, so that figures taken at different times can be set against the speed of the
machine at that time: one ``mj_step`` of the stack's plant standing on its feet (the plant of
motor_sim, held by a stiff PD at the nominal stance, 20 kHz), in thread CPU time.
"""
from __future__ import annotations

import statistics
import time

import numpy as np


def physics_step_us(repeats: int = 5, ticks: int = 100, cfg=None) -> dict:
    """Thread CPU time of one physics step [us]: median and fastest of ``repeats`` runs of
    ``ticks`` plant ticks (each ``io_dt / physics_dt`` steps) after a settling second."""
    from services.motor_sim.plant import Plant
    from shared.config import load_stack_config
    from shared.robot.layout import NJ
    from shared.robot.stance import nominal_qpos

    cfg = cfg or load_stack_config()
    plant = Plant(cfg.motor_sim, nominal_qpos(cfg.planner.stance))
    plant.set_setpoint(plant.q_joints().copy(), np.zeros(NJ), np.zeros(NJ), np.full(NJ, 400.0),
                       np.full(NJ, 10.0))
    for _ in range(200):                     # settle onto the four contacts
        plant.step_tick()
    per = []
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(ticks):
            plant.step_tick()
        per.append((time.thread_time() - t0) / (ticks * plant.substeps) * 1e6)
    return {"median": statistics.median(per), "min": min(per), "contacts": int(plant.d.ncon),
            "fell": bool(plant.fell)}


def describe(ref: dict) -> str:
    return (f"host reference: one mj_step of the standing plant {ref['median']:.1f} us "
            f"(fastest {ref['min']:.1f} us; thread CPU, this command)")
