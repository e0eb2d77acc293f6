"""`python -m services.faultshim --from KEY --to KEY2 [faults]`: republish messages with faults
(see services/faultshim/node.py and shared/faults.py; common options as for every service)."""
import sys

from shared.service import run_service
from services.faultshim.node import add_args, run

if __name__ == "__main__":
    sys.exit(run_service("faultshim", run, extra=add_args))
