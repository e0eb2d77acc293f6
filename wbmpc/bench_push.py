"""`wbmpc bench push-collision`: a leftward push while walking, the left leg in stance and the
right in swing, run with each way of handling self-collision; the plant's foot distance over time.

Each variant runs in process (lockstep, the harness of ``wbmpc run --transport inproc``): walk at
``--vx`` from t = 0, a push of ``--force`` N on the base towards +y (left) for ``--duration`` s at
``--at`` s (chosen in the gait so that the left foot is in stance and the right one swings: with
the default gait the right foot swings from 0.06 to 0.30 s of every 0.6 s cycle after the walk
starts, here from t = 1.83 s), then the walk goes on. The foot distance is what the plant
measures on the model's collision sites (``shared.robot.collision``): the smallest of the four
foot-foot sphere pairs, < 0 when the spheres overlap. Variants: ``simple`` (a plane at the left
foot), ``full`` (19 sphere pairs), ``full+cbf`` (and the CBF at k = 0). The relaxed-barrier
penalty of the paper's Fig. 7 is not implemented.
"""
from __future__ import annotations

import sys

import mujoco
import numpy as np

from shared.config import load_stack_config
from shared.messages import Push, VelocityCommand
from shared.robot import MODEL_PATH
from shared.robot.collision import SiteDistances
from services.planner.options import add_qp_option
from wbmpc.harness import run_inproc
from wbmpc.run import write_json

VARIANTS = (("simple", False), ("full", False), ("full", True))


def _name(collision: str, cbf: bool) -> str:
    return collision + ("+cbf" if cbf else "")


def run_variant(collision: str, cbf: bool, force: float, at: float, duration: float, vx: float,
                t_end: float, sets: tuple[str, ...] = ()) -> dict:
    cfg = load_stack_config(sets=("planner.mode=nmpc", f"planner.nmpc.collision={collision}",
                                  f"planner.nmpc.cbf={'true' if cbf else 'false'}", *sets), mode="lockstep")
    cmd = VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=vx, vy=0.0, wz=0.0, height=cfg.commands.default_height)
    push = Push(seq=1, t_ns=0, t_apply_ns=int(round(at * 1e9)), body="base", force=np.array([0.0, force, 0.0]),
                torque=np.zeros(3), duration_s=duration)
    print(f"push-collision: {_name(collision, cbf)}, {force} N for {duration} s at {at} s ...", file=sys.stderr,
          flush=True)
    trace = run_inproc(cfg, ((0.0, cmd), (at, push)), t_end)
    t, qpos, _ = trace.arrays()
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    sd = SiteDistances(m)
    foot = np.empty(len(t))
    plane = np.empty(len(t))
    for i, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        v = sd.by_group(d)
        foot[i], plane[i] = v["foot_foot"], v["foot_plane"]
    dt = np.diff(t, prepend=t[0]) * 1e-9
    after = t >= int(round(at * 1e9))
    return {"variant": _name(collision, cbf), "fell": bool(trace.fell),
            "worst_violation_cm": float(max(0.0, -foot.min()) * 100), "violated_s": float(dt[foot < 0].sum()),
            "min_foot_distance_cm": float(foot.min() * 100), "min_foot_distance_after_push_cm": float(foot[after].min() * 100),
            "min_foot_plane_cm": float(plane.min() * 100),
            "t_s": (t * 1e-9).tolist(), "foot_distance_m": foot.tolist(), "foot_plane_m": plane.tolist()}


def plot(rows: list[dict], at: float, duration: float, force: float, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for r in rows:
        ax.plot(r["t_s"], np.array(r["foot_distance_m"]) * 100,
                label=f"{r['variant']} (worst {r['worst_violation_cm']:.1f} cm{', fell' if r['fell'] else ''})")
    ax.axvspan(at, at + duration, color="0.8", label=f"push {force:g} N, {duration:g} s")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("foot-foot sphere distance (plant) [cm]")
    ax.set_title("lateral push while walking: the foot-distance constraint")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main_push(args) -> int:
    rows = [run_variant(c, cbf, args.force, args.at, args.duration, args.vx, args.t_end, tuple(args.set))
            for c, cbf in VARIANTS]
    print(f"{'variant':>10} {'worst violation [cm]':>21} {'time violated [s]':>18} {'min after push [cm]':>20} fell")
    for r in rows:
        print(f"{r['variant']:>10} {r['worst_violation_cm']:21.2f} {r['violated_s']:18.3f} "
              f"{r['min_foot_distance_after_push_cm']:20.2f} {r['fell']}")
    if args.png:
        plot(rows, args.at, args.duration, args.force, args.png)
        print(f"plot: {args.png}")
    if args.json:
        write_json({"force_n": args.force, "at_s": args.at, "duration_s": args.duration, "vx": args.vx,
                    "rows": rows}, args.json)
    return 0


def add_parser(bs) -> None:
    b = bs.add_parser("push-collision", help="leftward push while walking, three ways of self-collision "
                                             "handling: the plant's foot distance over time (PNG, table)")
    b.add_argument("--force", type=float, default=60.0, help="push towards +y (left) on the base [N]")
    b.add_argument("--at", type=float, default=1.83, help="push start [s] (left stance, right swing)")
    b.add_argument("--duration", type=float, default=0.1, help="[s]")
    b.add_argument("--vx", type=float, default=0.2, help="walking command [m/s]")
    b.add_argument("--t-end", type=float, default=3.5, help="run length [s]")
    add_qp_option(b)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--png", default=None)
    b.add_argument("--json", default=None)
    b.set_defaults(func=main_push)
