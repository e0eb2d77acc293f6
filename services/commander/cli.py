"""Command line of the commander: ``wbmpc cmd vel ...`` / ``wbmpc cmd push ...``.

Also runnable as ``python -m services.commander cmd vel --vx 0.3``. Exit codes:
0 sent; 1 nothing sent because no subscriber matched within ``--timeout`` (or a transport
error); 2 bad input or configuration (nothing sent, one-line message on stderr).
"""
from __future__ import annotations

import argparse
import sys

from shared.errors import CommandError, ConfigError, WbmpcError

from services.commander.api import Commander, resolve_config, t_apply_ns_of
from services.commander.profiles import make_push, make_velocity

def _common(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--config", default=None,
                    help="stack YAML (default: the live stack's settings, else deploy/config/stack.yaml)")
    ap.add_argument("--base-port", type=int, default=None,
                    help="override transport.base_port (default: the live stack's)")
    ap.add_argument("--timeout", type=float, default=5.0,
                    help="seconds to wait for a subscriber before giving up (default 5)")
    ap.add_argument("--t-apply", type=float, default=0.0, metavar="S",
                    help="simulated time [s] from which it applies (default 0 = on receipt)")


def add_subparsers(sub: "argparse._SubParsersAction") -> argparse.ArgumentParser:
    """Add the ``cmd`` command (``vel`` and ``push``) to an argparse subparsers object."""
    cmd = sub.add_parser("cmd", help="send a velocity command or a push",
                         description="Send one validated velocity command (to the planner) or "
                                     "push (to motor_sim). Out-of-range input is rejected, "
                                     "never clamped.")
    kinds = cmd.add_subparsers(dest="cmd_kind", metavar="{vel,push}", required=True)

    vel = kinds.add_parser("vel", help="velocity and torso height command",
                           description="Publish a VelocityCommand on cmd/velocity.")
    vel.add_argument("--vx", type=float, default=0.0, help="forward velocity [m/s] (default 0)")
    vel.add_argument("--vy", type=float, default=0.0, help="lateral velocity [m/s] (default 0)")
    vel.add_argument("--wz", type=float, default=0.0, help="yaw rate [rad/s] (default 0)")
    vel.add_argument("--height", type=float, default=None,
                     help="torso height [m] (default commands.default_height)")
    _common(vel)
    vel.set_defaults(func=main_cmd, cmd_prog=vel.prog)

    push = kinds.add_parser("push", help="external wrench on a body of the plant",
                            description="Publish a Push on cmd/push.")
    push.add_argument("--body", required=True, help="body name (motor_sim.push_bodies)")
    push.add_argument("--force", type=float, nargs=3, required=True, metavar=("FX", "FY", "FZ"),
                      help="force, world frame [N]")
    push.add_argument("--torque", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                      metavar=("TX", "TY", "TZ"), help="torque, world frame [N m] (default 0)")
    push.add_argument("--duration", type=float, default=0.1, help="duration [s] (default 0.1)")
    _common(push)
    push.set_defaults(func=main_cmd, cmd_prog=push.prog)
    cmd.set_defaults(func=main_cmd, cmd_prog=cmd.prog)
    return cmd


def _err(args: argparse.Namespace, msg: str) -> None:
    print(f"{getattr(args, 'cmd_prog', 'wbmpc cmd')}: error: {msg}", file=sys.stderr)


def main_cmd(args: argparse.Namespace) -> int:
    """Validate, then send; returns the exit code (0 sent, 1 no subscriber, 2 bad input)."""
    kind = getattr(args, "cmd_kind", None)
    if kind not in ("vel", "push"):
        _err(args, "expected 'vel' or 'push'")
        return 2
    # 1. validate everything before opening a session: bad input sends nothing
    try:
        if not args.timeout > 0:                    # also rejects nan
            raise CommandError(f"--timeout = {args.timeout}: must be a number > 0 [s]")
        cfg, _ = resolve_config(args.config, args.base_port)
        t_apply_ns = t_apply_ns_of(args.t_apply)
        if kind == "vel":
            make_velocity(cfg.commands, args.vx, args.vy, args.wz, args.height, t_apply_ns)
        else:
            make_push(cfg.commands, tuple(cfg.motor_sim.push_bodies), args.body,
                      tuple(args.force), tuple(args.torque), args.duration, t_apply_ns)
    except (CommandError, ConfigError) as e:
        _err(args, str(e))
        return 2
    # 2. send
    try:
        with Commander(args.config, args.base_port, connect_timeout=args.timeout) as c:
            if kind == "vel":
                m = c.velocity(args.vx, args.vy, args.wz, args.height, args.t_apply)
                print(f"sent velocity on {c.topics.cmd_velocity}: seq={m.seq} vx={m.vx:g} "
                      f"vy={m.vy:g} wz={m.wz:g} height={m.height:g} t_apply_ns={m.t_apply_ns}")
            else:
                m = c.push(args.body, tuple(args.force), tuple(args.torque), args.duration,
                           args.t_apply)
                print(f"sent push on {c.topics.cmd_push}: seq={m.seq} body={m.body} "
                      f"force={[float(x) for x in m.force]} torque={[float(x) for x in m.torque]} "
                      f"duration_s={m.duration_s:g} t_apply_ns={m.t_apply_ns}")
    except WbmpcError as e:
        _err(args, str(e))
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m services.commander cmd ...``: the same parser and handler as ``wbmpc cmd``."""
    ap = argparse.ArgumentParser(prog="python -m services.commander",
                                 description="wbmpc commander")
    sub = ap.add_subparsers(dest="command", metavar="{cmd}", required=True)
    add_subparsers(sub)
    args = ap.parse_args(argv)
    return args.func(args)
