"""The `wbmpc` console entry point: up, down, status, cmd, run."""
from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from shared.config import load_stack_config
from shared.errors import ConfigError, WbmpcError
from services.planner.options import add_qp_option
from wbmpc.stack import RUNS, Stack, new_run_dir

CURRENT = RUNS / "current"


def _sets(args) -> tuple[str, ...]:
    sets = list(getattr(args, "set", []) or [])
    if getattr(args, "planner_mode", None):
        sets.append(f"planner.mode={args.planner_mode}")
    if getattr(args, "record", None):
        sets.append(f"recorder.level={args.record}")
    return tuple(sets)


def _cfg(args, **over):
    cfg = load_stack_config(args.config, sets=_sets(args))
    if getattr(args, "base_port", None) is not None:
        over["transport"] = dataclasses.replace(cfg.transport, base_port=args.base_port)
    return dataclasses.replace(cfg, **over) if over else cfg


def cmd_up(args) -> int:
    if CURRENT.exists() and Stack.attach(CURRENT) is not None:
        print(f"a stack is already up in {CURRENT.resolve()}; run `wbmpc down` first", file=sys.stderr)
        return 1
    cfg = _cfg(args)
    run_dir = new_run_dir("stack")
    stack = Stack(run_dir, config=args.config, mode="realtime", seed=cfg.seed,
                  base_port=cfg.transport.base_port, sets=_sets(args))
    stack.up()
    if CURRENT.is_symlink() or CURRENT.exists():
        CURRENT.unlink()
    CURRENT.symlink_to(run_dir.name)
    print(f"stack up (realtime) in {run_dir}")
    print(f"  logs:      {run_dir / 'logs'}")
    if cfg.recorder.level == "off":
        print("  recording: off (--record light|full to record)")
    else:
        seg = stack.rrd.with_name(f"{stack.rrd.stem}.*{stack.rrd.suffix}")
        print(f"  recording: {stack.rrd}, then {seg.name} segments ({cfg.recorder.level}; open with: "
              f"rerun {stack.rrd.with_name(stack.rrd.stem + '*' + stack.rrd.suffix)})")
    print("  drive it:  wbmpc cmd vel --vx 0.0   |   wbmpc cmd push --body base --force 0 20 0 --duration 0.1")
    return 0


def _current_stack() -> Stack | None:
    return Stack.attach(CURRENT) if CURRENT.exists() else None


def cmd_status(args) -> int:
    st = _current_stack()
    if st is None:
        print("no stack is up")
        return 3
    print(f"stack in {st.run_dir}")
    for name, state in st.status().items():
        print(f"  {name:13s} {state}")
    return 0


def cmd_down(args) -> int:
    st = _current_stack()
    if st is None:
        print("no stack is up")
        return 0
    st.down()
    print(f"stack stopped; logs and recording in {st.run_dir}")
    return 0


def cmd_run(args) -> int:
    from services.commander.profiles import load_scenario
    from wbmpc.run import run_scenario, write_json
    try:
        cfg = _cfg(args, mode=args.mode, seed=args.seed)
        scen = load_scenario(args.scenario, cfg.commands, cfg.motor_sim.push_bodies)
    except (ConfigError, WbmpcError) as e:
        print(f"wbmpc run: {e}", file=sys.stderr)
        return 2
    duration = args.duration if args.duration is not None else scen.duration_s
    if not duration > 0:
        print("wbmpc run: --duration must be positive", file=sys.stderr)
        return 2
    run_dir = new_run_dir(Path(args.scenario).stem)
    rrd = Path(args.rrd) if args.rrd else run_dir / "recording.rrd"
    json_path = args.json if args.json else str(run_dir / "summary.json")
    print(f"wbmpc run {args.scenario}: {duration:.1f} s, {cfg.mode}, {args.transport}, seed {cfg.seed}",
          file=sys.stderr)
    try:
        summary, _ = run_scenario(cfg, scen.events, duration, args.transport, run_dir, rrd, args.config,
                                  _sets(args))
    except WbmpcError as e:
        print(f"wbmpc run: {e}", file=sys.stderr)
        return 1
    summary["scenario"] = scen.name
    summary["recording"] = str(rrd)
    write_json(summary, json_path)
    if json_path != str(run_dir / "summary.json"):
        write_json(summary, str(run_dir / "summary.json"))
    th = summary["torso_height_m"]
    print(f"fell: {summary['fell']}  torso height min/mean/final {th['min']:.3f}/{th['mean']:.3f}/"
          f"{th['final']:.3f} m  planner {summary['planner']['rate_hz']:.0f} Hz  "
          f"fallback ticks {summary['interpolator']['fallback_ticks']}  "
          f"real-time factor {summary['motor_sim']['realtime_factor']:.2f}", file=sys.stderr)
    print(f"summary:   {run_dir / 'summary.json'}", file=sys.stderr)
    print(f"recording: {rrd}\n  open it with: rerun {rrd}", file=sys.stderr)
    return 0


def cmd_build(args) -> int:
    """Generate and compile the NMPC derivatives (cached on disk) for each requested dt."""
    import time
    from services.planner.nmpc.solver import Nmpc
    for dt in args.dt or [load_stack_config(args.config, sets=_sets(args)).planner.dt_s]:
        cfg = load_stack_config(args.config, sets=(*_sets(args), f"planner.dt_s={dt}"))
        t0 = time.monotonic()
        n = Nmpc(cfg.planner)
        how = f"compiled in {n.compile_s:.1f} s" if n.compile_s else "already in the cache"
        print(f"NMPC dt {dt} s (N {n.n}): {n.size['n_variables']} variables, "
              f"{n.size['n_constraints']} constraints; derivatives {how}; "
              f"set-up {time.monotonic() - t0:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wbmpc", description="whole-body NMPC stack for a humanoid")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("--config", default=None, help="stack YAML (default deploy/config/stack.yaml)")
        add_qp_option(p)
        p.add_argument("--base-port", type=int, default=None, help="override transport.base_port")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override one config value, e.g. planner.nmpc.admm_iters=40 (repeatable)")

    def record(p):
        p.add_argument("--record", choices=("off", "light", "full"), default=None,
                       help="recording level (= --set recorder.level=...; default: the config's, light)")

    p = sub.add_parser("up", help="start every service (realtime) under the process supervisor")
    common(p)
    record(p)
    p.set_defaults(func=cmd_up)
    p = sub.add_parser("down", help="stop the supervised stack (recordings flushed)")
    p.set_defaults(func=cmd_down)
    p = sub.add_parser("status", help="state of each supervised service")
    p.set_defaults(func=cmd_status)
    p = sub.add_parser("build", help="generate and compile the NMPC derivatives (cached; done by set-up)")
    common(p)
    p.add_argument("--dt", type=float, nargs="+", default=None,
                   help="knot spacings [s] to build for (default: planner.dt_s of the config)")
    p.set_defaults(func=cmd_build)
    p = sub.add_parser("run", help="run a scenario closed loop and write a recording and a summary")
    common(p)
    p.add_argument("scenario", help="scenario file, e.g. scenarios/stand.yaml")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--transport", choices=("zenoh", "inproc"), default="zenoh")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--planner-mode", choices=("static", "nmpc"), default=None)
    record(p)
    p.add_argument("--rrd", default=None, help="recording path (default runs/<id>/recording.rrd)")
    p.add_argument("--json", default=None, help="summary path, '-' for stdout (default runs/<id>/summary.json)")
    p.set_defaults(func=cmd_run)
    from services.commander.cli import add_subparsers
    add_subparsers(sub)
    from wbmpc.bench import add_subparsers as add_bench
    add_bench(sub)
    from wbmpc.table import add_subparsers as add_table
    add_table(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except WbmpcError as e:
        print(f"wbmpc: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
