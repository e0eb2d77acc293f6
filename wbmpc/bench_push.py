"""`wbmpc bench push-collision`: the paper's Fig. 7 experiment, a leftward push while walking (the
left leg in stance, the right in swing), run with each of the three ways of handling the
self-collision rows (10); the plant's foot distance over time.

The run is ``scenarios/push_lateral.yaml`` (``--scenario``): walk at 0.2 m/s from the standing
start, a push towards +y (left) on the base for 0.1 s at 1.83 s (with the default gait the right
foot swings from 0.06 to 0.30 s of every 0.6 s cycle after the walk starts, here from t = 1.83 s),
walk on. ``--force`` replaces the push's size (its direction kept). Each way runs in process
(lockstep, the harness of ``wbmpc run --transport inproc``) with the collision model
``--collision`` (default full) and ``--admm-iters`` fixed ADMM iterations (default 200: the
paper's largest; the stack runs 20, where the CBF way behaves differently, see the README), and
writes its recording:

- ``admm``: the rows as QP constraints at knots 1..N, solved with the fixed ADMM iterations;
- ``admm+cbf``: the same, and the control barrier function (11) at k = 0;
- ``barrier``: the rows moved into the cost as a relaxed log barrier (``nmpc/barrier.py``).

The foot distance is what the plant measures on the model's collision sites
(``shared.robot.collision``): the smallest of the four foot-foot sphere pairs, < 0 when the
spheres overlap.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from shared.config import load_stack_config
from shared.errors import ConfigError
from shared.messages import Plan, Push
from shared.robot import MODEL_PATH
from services.planner.options import COLLISION_MODELS, add_qp_option
from wbmpc.run import recording_writer, write_json

#: (name, config overrides) of the three ways of Fig. 7
WAYS = (("admm", ("planner.nmpc.collision_method=constraint", "planner.nmpc.cbf=false")),
        ("admm+cbf", ("planner.nmpc.collision_method=constraint", "planner.nmpc.cbf=true")),
        ("barrier", ("planner.nmpc.collision_method=barrier", "planner.nmpc.cbf=false")))
DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "push_lateral.yaml"


def load_push_scenario(path: str | Path, force: float | None, sets: tuple[str, ...] = ()):
    """(events, duration [s], the push) of the scenario, its one push scaled to ``force`` [N]."""
    from services.commander.profiles import load_scenario
    cfg = load_stack_config(sets=sets)
    scen = load_scenario(path, cfg.commands, cfg.motor_sim.push_bodies)
    pushes = [i for i, (_, m) in enumerate(scen.events) if isinstance(m, Push)]
    if len(pushes) != 1:
        raise ConfigError(f"{path}: push-collision needs exactly one push event, found {len(pushes)}")
    events = list(scen.events)
    t, p = events[pushes[0]]
    if force is not None:
        if not force > 0:
            raise ConfigError(f"--force must be positive, got {force}")
        p = dataclasses.replace(p, force=np.asarray(p.force, dtype=float) * (force / np.linalg.norm(p.force)))
        events[pushes[0]] = (t, p)
    return tuple(events), scen.duration_s, (t, p)


def run_way(name: str, collision: str, events: tuple, duration_s: float, push_at: float,
            sets: tuple[str, ...] = (), rrd: str | None = None) -> dict:
    """One way of Fig. 7: the run, its plant foot distances and their summary."""
    import mujoco

    from shared.robot.collision import SiteDistances
    from wbmpc.harness import run_inproc
    overrides = dict(WAYS)[name]
    cfg = load_stack_config(sets=("planner.mode=nmpc", f"planner.nmpc.collision={collision}", *overrides, *sets),
                            mode="lockstep")
    print(f"push-collision: {name} ({collision} model) ...", file=sys.stderr, flush=True)
    writer = recording_writer(cfg, rrd)
    plans = {"n": 0, "cbf_min": None}

    def seen(msg) -> None:
        if writer is not None:
            writer.write(msg)
        if isinstance(msg, Plan) and msg.mode == "nmpc":
            plans["n"] += 1
            if "cbf" in msg.margins:
                c = msg.margins["cbf"]
                plans["cbf_min"] = c if plans["cbf_min"] is None else min(plans["cbf_min"], c)
    try:
        trace = run_inproc(cfg, events, duration_s, on_message=seen)
    finally:
        if writer is not None:
            writer.close()
    t, qpos, _ = trace.arrays()
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    sd = SiteDistances(m)
    foot = np.empty(len(t))
    for i, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        foot[i] = sd.by_group(d)["foot_foot"]
    dt = np.diff(t, prepend=t[0]) * 1e-9
    after = t >= int(round(push_at * 1e9))
    return {"way": name, "collision": collision, "fell": bool(trace.fell), "recording": rrd,
            "plans": plans["n"], "plan_cbf_min": plans["cbf_min"],
            "worst_violation_cm": float(max(0.0, -foot.min()) * 100),
            "worst_violation_after_push_cm": float(max(0.0, -foot[after].min()) * 100),
            "violated_s": float(dt[foot < 0].sum()),
            "min_foot_distance_after_push_cm": float(foot[after].min() * 100),
            "mean_foot_distance_after_push_cm": float(foot[after].mean() * 100),
            "t_s": (t * 1e-9).tolist(), "foot_distance_m": foot.tolist()}


def plot(rows: list[dict], at: float, duration: float, force: float, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for r in rows:
        ax.plot(r["t_s"], np.array(r["foot_distance_m"]) * 100,
                label=f"{r['way']} (worst {r['worst_violation_cm']:.1f} cm{', fell' if r['fell'] else ''})")
    ax.axvspan(at, at + duration, color="0.8", label=f"push {force:g} N, {duration:g} s")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("foot-foot sphere distance (plant) [cm]")
    ax.set_title(f"lateral push while walking: the foot-distance constraint ({rows[0]['collision']} model)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main_push(args) -> int:
    if args.admm_iters < 1:
        print("wbmpc bench push-collision: --admm-iters must be at least 1", file=sys.stderr)
        return 2
    sets = (f"planner.nmpc.admm_iters={args.admm_iters}", *args.set)
    try:
        events, duration, (at, push) = load_push_scenario(args.scenario, args.force, sets)
    except ConfigError as e:
        print(f"wbmpc bench push-collision: {e}", file=sys.stderr)
        return 2
    duration = args.t_end if args.t_end is not None else duration
    if not duration > at:
        print(f"wbmpc bench push-collision: the run ({duration} s) must go on past the push at {at} s",
              file=sys.stderr)
        return 2
    force = float(np.linalg.norm(push.force))
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    rows = [run_way(name, args.collision, events, duration, at, sets,
                    str(out / f"{name.replace('+', '_')}.rrd") if out is not None else None)
            for name, _ in WAYS]
    print(f"push {force:g} N for {push.duration_s:g} s at {at:g} s, {args.collision} model, "
          f"{args.admm_iters} ADMM iterations, lockstep:")
    print(f"{'way':>9} {'worst violation [cm]':>21} {'after the push [cm]':>20} {'time violated [s]':>18} "
          f"{'min / mean distance after [cm]':>31} fell")
    for r in rows:
        print(f"{r['way']:>9} {r['worst_violation_cm']:21.2f} {r['worst_violation_after_push_cm']:20.2f} "
              f"{r['violated_s']:18.3f} {r['min_foot_distance_after_push_cm']:15.2f} / "
              f"{r['mean_foot_distance_after_push_cm']:5.2f}       {r['fell']}")
    png = args.png or (str(out / "foot_distance.png") if out is not None else None)
    if png:
        plot(rows, at, push.duration_s, force, png)
        print(f"plot: {png}")
    if out is not None:
        print(f"recordings: {', '.join(r['recording'] for r in rows)}")
    if args.json:
        write_json({"force_n": force, "at_s": at, "duration_s": push.duration_s, "collision": args.collision,
                    "admm_iters": args.admm_iters,
                    "scenario": str(args.scenario), "rows": rows}, args.json)
    return 0


def add_parser(bs) -> None:
    b = bs.add_parser("push-collision", help="Fig. 7: leftward push while walking, three ways of handling "
                                             "self-collision; the plant's foot distance over time (PNG, table, "
                                             "recordings)")
    b.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="a scenario with one push "
                                                                     "(default scenarios/push_lateral.yaml)")
    b.add_argument("--force", type=float, default=None, help="the push's size [N] (default: the scenario's)")
    b.add_argument("--collision", choices=COLLISION_MODELS, default="full", help="collision model (default full)")
    b.add_argument("--admm-iters", type=int, default=200,
                   help="fixed ADMM iterations per QP (default 200, the paper's largest; the stack's is 20)")
    b.add_argument("--t-end", type=float, default=None, help="run length [s] (default: the scenario's)")
    add_qp_option(b)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--out", default=None, help="directory for the three recordings and foot_distance.png")
    b.add_argument("--png", default=None, help="the plot's path (default OUT/foot_distance.png with --out)")
    b.add_argument("--json", default=None)
    b.set_defaults(func=main_push)
