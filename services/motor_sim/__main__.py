"""`python -m services.motor_sim`: run the motor_sim node (see shared/service.py for the common options)."""
import argparse
import sys

from shared.service import run_service
from services.motor_sim.node import run


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--wait-start", action="store_true",
                    help="wait for a 'start' control message before stepping (always so in lockstep)")
    ap.add_argument("--remap", action="append", default=[], metavar="NAME=KEY",
                    help="subscribe to KEY instead of the stack key NAME (setpoint, cmd/push, "
                         "control), e.g. setpoint=faults/humanoid/setpoint behind a fault shim")


if __name__ == "__main__":
    sys.exit(run_service("motor_sim", run, extra=add_args))
