"""`python -m services.interpolator`: run the interpolator node (see shared/service.py for the common options)."""
import argparse
import sys

from shared.service import run_service
from services.interpolator.node import run


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--remap", action="append", default=[], metavar="NAME=KEY",
                    help="subscribe to KEY instead of the stack key NAME (state, plan), e.g. "
                         "plan=faults/humanoid/plan behind a fault shim (repeatable)")


if __name__ == "__main__":
    sys.exit(run_service("interpolator", run, extra=add_args))
