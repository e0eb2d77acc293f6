"""`python -m services.planner`: run the planner node (see shared/service.py for the common options)."""
import argparse
import sys

from shared.service import run_service
from services.planner.node import run
from services.planner.options import add_planner_options


def add_args(ap: argparse.ArgumentParser) -> None:
    """The planner service's options beyond the common ones (shared/service.py)."""
    add_planner_options(ap)
    ap.add_argument("--remap", action="append", default=[], metavar="NAME=KEY",
                    help="subscribe to KEY instead of the stack key NAME (state, cmd/velocity), "
                         "e.g. state=faults/humanoid/state behind a fault shim (repeatable)")


if __name__ == "__main__":
    sys.exit(run_service("planner", run, extra=add_args))
