"""``python -m services.recorder (--rrd PATH | --connect URL) [common service options]``."""
from __future__ import annotations

import argparse
import sys

from shared.service import run_service


def _args(ap: argparse.ArgumentParser) -> None:
    out = ap.add_mutually_exclusive_group(required=True)
    out.add_argument("--rrd", default=None, help="write the recording to this .rrd file")
    out.add_argument("--connect", default=None, metavar="URL",
                     help="stream to a live viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    ap.add_argument("--application-id", default="wbmpc", help="Rerun application id")
    ap.add_argument("--recording-id", default=None, help="Rerun recording id (default: random)")


def _run(cfg, args, stop):
    from services.recorder.node import run   # imported after argument parsing (rerun is slow to import)
    return run(cfg, args, stop)


def main(argv: list[str] | None = None) -> int:
    return run_service("recorder", _run, argv, _args)


if __name__ == "__main__":
    sys.exit(main())
