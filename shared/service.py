"""Common entry point of every service process: arguments, config, logging, signals.

``python -m services.<name> [--config PATH] [--mode realtime|lockstep] [--seed N]
[--base-port P] [--set KEY=VALUE ...] [--log-level LEVEL] [extra service options]``
"""
from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import gc
import logging
import signal
import sys
import threading
from typing import Callable

from shared.config import StackConfig, load_stack_config
from shared.errors import WbmpcError
from shared.placement import Placement

STOP_DUMP_S = 8.0      #: after a stop signal, dump the threads' stacks if still running this long (supervisord: 10 s)


def freeze_gc() -> int:
    """Once a service is set up (models loaded, solvers built): collect, then move every object
    alive into the collector's permanent generation (``gc.freeze``), so that the full collections of
    the running loop no longer walk the set-up's objects (measured in process here: one full
    collection of the planner's ~80 000 objects took 38 ms, a stall of four planner periods).
    Returns the objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def parse_common(name: str, argv: list[str] | None,
                 extra: Callable[[argparse.ArgumentParser], None] | None = None
                 ) -> tuple[StackConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(prog=f"python -m services.{name}", description=f"wbmpc {name} service")
    ap.add_argument("--config", default=None, help="stack YAML (default deploy/config/stack.yaml)")
    ap.add_argument("--mode", choices=("realtime", "lockstep"), default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--base-port", type=int, default=None, help="override transport.base_port")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override one config value, e.g. planner.mode=nmpc (repeatable)")
    ap.add_argument("--log-level", default="INFO")
    if extra:
        extra(ap)
    args = ap.parse_args(argv)
    cfg = load_stack_config(args.config, sets=tuple(args.set))
    over = {}
    if args.mode:
        over["mode"] = args.mode
    if args.seed is not None:
        over["seed"] = args.seed
    if args.base_port is not None:
        over["transport"] = dataclasses.replace(cfg.transport, base_port=args.base_port)
    cfg = dataclasses.replace(cfg, **over) if over else cfg
    return cfg, args


def run_service(name: str, run: Callable[[StackConfig, argparse.Namespace, threading.Event], int],
                argv: list[str] | None = None,
                extra: Callable[[argparse.ArgumentParser], None] | None = None) -> int:
    """Parse arguments, install SIGINT/SIGTERM handlers that set ``stop``, run the node."""
    try:
        cfg, args = parse_common(name, argv, extra)
    except WbmpcError as e:
        print(f"{name}: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()

    def _on_signal(signum, _frame):
        logging.getLogger(name).info("signal %d: stopping", signum)
        stop.set()
        # a service still running STOP_DUMP_S later (supervisord kills at 10 s) dumps every thread's stack
        # to its log, so that a stuck shutdown says where it is stuck
        faulthandler.dump_traceback_later(STOP_DUMP_S, exit=False)

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    Placement(name, cfg.mode, cfg.cpus.placement).start(stop)
    try:
        return run(cfg, args, stop)
    except WbmpcError as e:
        logging.getLogger(name).error("%s", e)
        return 1
