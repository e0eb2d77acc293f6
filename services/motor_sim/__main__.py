"""`python -m services.motor_sim`: run the motor_sim node (see shared/service.py for the common options)."""
import sys

from shared.service import run_service
from services.motor_sim.node import add_args, run

if __name__ == "__main__":
    sys.exit(run_service("motor_sim", run, extra=add_args))
