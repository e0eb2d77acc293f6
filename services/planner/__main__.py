"""`python -m services.planner`: run the planner node (see shared/service.py for the common options)."""
import sys

from shared.service import run_service
from services.planner.node import add_args, run

if __name__ == "__main__":
    sys.exit(run_service("planner", run, extra=add_args))
