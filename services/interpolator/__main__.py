"""`python -m services.interpolator`: run the interpolator node (see shared/service.py for the common options)."""
import sys

from shared.service import run_service
from services.interpolator.node import add_args, run

if __name__ == "__main__":
    sys.exit(run_service("interpolator", run, extra=add_args))
