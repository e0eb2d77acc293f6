"""The `wbmpc` console entry point: up, down, status, reset, view, cmd, run, build, bench, table, campaign."""
from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from shared.config import load_stack_config
from shared.errors import ConfigError, WbmpcError
from services.planner.options import add_planner_options
from shared.livestack import NoStack, config_of, current_link, live_run, write_stack_file
from wbmpc.stack import Stack, new_run_dir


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
    current = current_link()
    if current.exists() and Stack.attach(current) is not None:
        print(f"a stack is already up in {current.resolve()}; run `wbmpc down` first", file=sys.stderr)
        return 1
    cfg = _cfg(args)
    run_dir = new_run_dir("stack")
    viewer, connect = None, None
    if args.viewer:
        from wbmpc.view import grpc_url, start_viewer, viewer_command
        port = args.viewer_port if args.viewer_port is not None else cfg.transport.base_port + 8
        cmd = viewer_command(None, web=args.viewer == "web", port=port,
                             web_port=port + 1)
        viewer, connect = start_viewer(cmd, run_dir / "logs" / "viewer.log"), grpc_url(port)
    stack = Stack(run_dir, config=args.config, mode="realtime", seed=cfg.seed,
                  base_port=cfg.transport.base_port, sets=_sets(args), connect=connect)
    eff = cfg if stack.credentials is None else dataclasses.replace(
        cfg, transport=dataclasses.replace(cfg.transport, credentials=str(stack.credentials)))
    settings = write_stack_file(run_dir, dataclasses.replace(eff, mode="realtime"), config=args.config,
                                sets=_sets(args), socket_path=stack.socket,
                                recording=connect or stack.rrd)
    if viewer is not None:
        import json
        data = json.loads(settings.read_text())
        data["viewer_pid"] = viewer.pid
        settings.write_text(json.dumps(data, indent=2) + "\n")
    try:
        stack.up()
    except WbmpcError:
        stack.down()
        _stop_viewer(run_dir)
        raise
    if current.is_symlink() or current.exists():
        current.unlink()
    current.symlink_to(run_dir.name)
    _wait_usable(eff)
    print(f"stack up (realtime) in {run_dir}")
    print(f"  logs:      {run_dir / 'logs'}")
    if cfg.recorder.level == "off":
        print("  recording: off (--record light|full to record)")
    elif connect:
        print(f"  recording: streamed live to the viewer at {connect}"
              + (f" (web viewer: http://127.0.0.1:{port + 1})" if args.viewer == "web" else ""))
    else:
        seg = stack.rrd.with_name(f"{stack.rrd.stem}.*{stack.rrd.suffix}")
        print(f"  recording: {stack.rrd}, then {seg.name} segments ({cfg.recorder.level}; open with: "
              f"wbmpc view)")
    print("  drive it:  wbmpc cmd vel --vx 0.0   |   wbmpc cmd push --body base --force 0 20 0 --duration 0.1")
    print("  watch it:  wbmpc status --watch     |   wbmpc reset   |   wbmpc down")
    return 0


def _wait_usable(cfg, timeout_s: float = 60.0) -> None:
    """Return once every service publishes its diag (subscribed and reachable with the run's
    settings, credentials included), so that a command sent next finds its subscriber."""
    from wbmpc.status import DIAG_SERVICES, DiagReader, no_diag_reason
    with DiagReader(cfg) as reader:
        missing = set(DIAG_SERVICES) - set(reader.sample(timeout_s=timeout_s))
        if missing:
            print(f"wbmpc up: no diag within {timeout_s:g} s from {', '.join(sorted(missing))}: "
                  f"{no_diag_reason(cfg, reader.peers())}", file=sys.stderr)


def _stop_viewer(run_dir: Path) -> None:
    import json
    import signal
    try:
        pid = json.loads((run_dir / "stack.json").read_text()).get("viewer_pid")
    except (OSError, ValueError):
        return
    if pid:      # the viewer was started in its own session: its process group (rerun's wrapper and binary)
        try:
            os.killpg(int(pid), signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            pass


def _current_stack() -> Stack | None:
    current = current_link()
    return Stack.attach(current) if current.exists() else None


def _live(args):
    """(run folder, settings, effective config) of the live stack; exits 3 if none runs."""
    try:
        run_dir, settings = live_run()
    except NoStack as e:
        print(f"wbmpc {args.command}: {e}", file=sys.stderr)
        raise SystemExit(3)
    return run_dir, settings, config_of(settings)


def _own_stdout():
    """A stream on the real stdout, with file descriptor 1 pointed at stderr: what native code
    (Zenoh's log) writes to stdout lands on stderr and never in the JSON or the table."""
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    return out


def cmd_status(args) -> int:
    from wbmpc.status import DiagReader, format_report, no_diag_reason, print_json, report
    if args.count is not None and args.count < 1:
        print("wbmpc status: --count must be >= 1", file=sys.stderr)
        return 2
    run_dir, settings, cfg = _live(args)
    out = _own_stdout()
    st = Stack.attach(run_dir)
    n = args.count if args.count is not None else (None if args.watch else 1)
    with DiagReader(cfg) as reader:
        i = 0
        try:
            while n is None or i < n:
                if i:
                    import time
                    time.sleep(args.period)
                services = st.status() if st is not None else {}
                diags = reader.sample(timeout_s=args.timeout)
                r = report(services, diags, run_dir, settings)
                if args.json:
                    print_json(r, out, indent=None if (args.watch or args.count) else 2)
                else:
                    if args.watch and out.isatty():
                        print("\033[H\033[J", end="", file=out)
                    print(format_report(r), file=out, flush=True)
                if not diags:
                    print(f"wbmpc status: no diag within {args.timeout:g} s: "
                          f"{no_diag_reason(cfg, reader.peers())}", file=sys.stderr)
                    return 1
                i += 1
        except KeyboardInterrupt:
            pass
    return 0


def cmd_reset(args) -> int:
    from wbmpc.status import DiagReader, send_reset
    run_dir, _, cfg = _live(args)
    with DiagReader(cfg) as reader:
        before, after = send_reset(reader, timeout_s=args.timeout)
    b, a = before.values, after.values
    print(f"reset: episode {a.get('episode')} started at t = {a.get('sim_time_s', 0):.3f} s from the "
          f"nominal stance at the origin (episode {b.get('episode')} ended at t = "
          f"{b.get('sim_time_s', 0):.3f} s, fell: {b.get('fell')}); no process restarted")
    return 0


def cmd_down(args) -> int:
    st = _current_stack()
    if st is None:
        print("no stack is up")
        return 0
    summary = _episode_summary(st.run_dir)
    st.down()
    _stop_viewer(st.run_dir)
    if summary:
        from wbmpc.run import write_json
        write_json(summary, str(st.run_dir / "summary.json"))
        print(f"episodes: {summary['episodes']}, falls: {summary['falls']}, simulated "
              f"{summary['run_sim_time_s']:.1f} s; summary in {st.run_dir / 'summary.json'}")
    print(f"stack stopped; logs and recording in {st.run_dir}")
    return 0


def _episode_summary(run_dir: Path) -> dict | None:
    """The run summary of a supervised stack from its services' last diag (episodes, falls)."""
    from shared.livestack import read_stack_file
    from wbmpc.status import DiagReader, report
    try:
        cfg = config_of(read_stack_file(run_dir))
        with DiagReader(cfg) as reader:
            diags = reader.sample(timeout_s=2.0)
    except WbmpcError:
        return None
    ms = diags.get("motor_sim")
    if ms is None:
        return None
    r = report({}, diags, run_dir)
    return {"episodes": r["episode"], "falls": r["falls"], "run_sim_time_s": r["run_sim_time_s"],
            "last_episode": {"sim_time_s": r["sim_time_s"], "fell": r["fell"], "fell_at_s": r["fell_at_s"],
                             "torso_height_m": r["torso_height_m"]},
            "planner": r["planner"], "interpolator": r["interpolator"],
            "diag": {s: d.values for s, d in diags.items()}}


def cmd_view(args) -> int:
    import subprocess
    from wbmpc.view import find_recording, viewer_command
    files = find_recording(args.run)
    cmd = viewer_command(files, web=args.web, bind=args.bind, port=args.port, web_port=args.web_port)
    shown = str(files[0]) + (f" and {len(files) - 1} more segments" if len(files) > 1 else "")
    print(f"opening {shown}" + (f" in the web viewer: http://{args.bind}:{args.web_port}" if args.web else ""),
          flush=True)
    try:
        return subprocess.run(cmd).returncode
    except KeyboardInterrupt:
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
          f"interpolator {summary['interpolator']['ticks_per_s']:.0f} ticks/s  "
          f"fallback ticks {summary['interpolator']['fallback_ticks']}  "
          f"real-time factor {summary['motor_sim']['realtime_factor']:.2f}", file=sys.stderr)
    print(f"summary:   {run_dir / 'summary.json'}", file=sys.stderr)
    print(f"recording: {rrd}\n  open it with: rerun {rrd}", file=sys.stderr)
    return 0


def cmd_build(args) -> int:
    """Generate and compile the NMPC derivatives (cached on disk) for each requested dt (default: the
    planner's, and the coarse NMPC's if it has one)."""
    import time
    from services.planner.nmpc.solver import Nmpc
    pc = load_stack_config(args.config, sets=_sets(args)).planner
    for dt in args.dt or [pc.dt_s, *([pc.coarse.dt_s] if pc.coarse.dt_s > pc.dt_s else [])]:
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
        add_planner_options(p)
        p.add_argument("--base-port", type=int, default=None, help="override transport.base_port")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override one config value, e.g. planner.nmpc.admm_iters=40 (repeatable)")

    def record(p):
        p.add_argument("--record", choices=("off", "light", "full"), default=None,
                       help="recording level (= --set recorder.level=...; default: the config's, light)")

    p = sub.add_parser("up", help="start every service (realtime) under the process supervisor")
    common(p)
    record(p)
    p.add_argument("--viewer", nargs="?", const="native", choices=("native", "web"), default=None,
                   help="stream the recording live to a Rerun viewer started on 127.0.0.1 "
                        "(native, or web) instead of writing recording.rrd")
    p.add_argument("--viewer-port", type=int, default=None,
                   help="the viewer's gRPC port (default base port + 8; web viewer on the next one)")
    p.set_defaults(func=cmd_up)
    p = sub.add_parser("down", help="stop the supervised stack (recordings flushed, summary written)")
    p.set_defaults(func=cmd_down)
    p = sub.add_parser("status", help="the live stack: services, the robot, planner and interpolator",
                       description="Services' supervisor states and the live figures from their diag. "
                                   "Exit 3: no stack is running.")
    p.add_argument("--json", action="store_true", help="print JSON (one line per refresh with --watch)")
    p.add_argument("--watch", action="store_true", help="refresh until Ctrl-C")
    p.add_argument("--count", type=int, default=None, help="refresh N times, then exit")
    p.add_argument("--period", type=float, default=1.0, help="seconds between refreshes (default 1)")
    p.add_argument("--timeout", type=float, default=3.0,
                   help="seconds to wait for the services' diag (default 3)")
    p.set_defaults(func=cmd_status)
    p = sub.add_parser("reset", help="put the robot back standing at the origin (a new episode, "
                                     "no process restarted)")
    p.add_argument("--timeout", type=float, default=20.0,
                   help="seconds to wait for motor_sim to start the new episode (default 20)")
    p.set_defaults(func=cmd_reset)
    p = sub.add_parser("view", help="open a recording in the Rerun viewer (newest by default)")
    p.add_argument("run", nargs="?", default=None, help="an .rrd file, a run folder or a run id")
    p.add_argument("--web", action="store_true", help="serve the web viewer instead (on --bind)")
    p.add_argument("--bind", default="127.0.0.1", help="loopback address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=9876, help="the viewer's gRPC port (default 9876)")
    p.add_argument("--web-port", type=int, default=9090, help="the web viewer's HTTP port (default 9090)")
    p.set_defaults(func=cmd_view)
    p = sub.add_parser("build", help="generate and compile the NMPC derivatives (cached; done by set-up)")
    common(p)
    p.add_argument("--dt", type=float, nargs="+", default=None,
                   help="knot spacings [s] to build for (default: planner.dt_s and planner.coarse.dt_s of the config)")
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
    from wbmpc.bench_kill import add_parser as add_bench_kill
    add_bench_kill(next(a for a in sub.choices["bench"]._actions if isinstance(a, argparse._SubParsersAction)))
    from wbmpc.table import add_subparsers as add_table
    add_table(sub)
    from wbmpc.campaign.cli import add_subparsers as add_campaign
    add_campaign(sub)
    return ap


def _terminated(signum, frame) -> None:
    """SIGTERM (a process manager, ``timeout``, a test's teardown) as an exit of the main thread, so that
    a command's cleanup runs as on Ctrl-C: ``wbmpc run`` and the benches take their supervised stack
    down instead of leaving it running. A second SIGTERM during that cleanup is ignored."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    ap = build_parser()
    args = ap.parse_args(argv)
    installed = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminated) if installed else None
    try:
        return args.func(args)
    except WbmpcError as e:
        print(f"wbmpc: {e}", file=sys.stderr)
        return 1
    finally:
        if installed:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
