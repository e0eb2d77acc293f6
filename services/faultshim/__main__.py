"""`python -m services.faultshim --from KEY --to KEY2 [faults]`: republish messages with faults
(see services/faultshim/node.py and shared/faults.py; common options as for every service)."""
import argparse
import sys

from shared.service import run_service
from services.faultshim.node import run


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--from", dest="src", required=True, metavar="KEY",
                    help="key to read (a stack name such as plan, or a full key)")
    ap.add_argument("--to", dest="dst", required=True, metavar="KEY2",
                    help="key to republish on, e.g. faults/humanoid/plan")
    ap.add_argument("--drop", type=float, default=0.0, metavar="P", help="drop probability")
    ap.add_argument("--delay", type=float, default=0.0, metavar="S", help="added latency [s]")
    ap.add_argument("--duplicate", type=float, default=0.0, metavar="P", help="duplicate probability")
    ap.add_argument("--reorder", type=float, default=0.0, metavar="P",
                    help="probability that a message swaps with the next one")
    ap.add_argument("--truncate", type=float, default=0.0, metavar="P", help="truncation probability")
    ap.add_argument("--flip", type=float, default=0.0, metavar="P", help="one-bit-flip probability")
    ap.add_argument("--skip", type=int, default=0, metavar="N",
                    help="pass the first N messages untouched (the faults start after them)")
    ap.add_argument("--name", default="faultshim", help="name of its diag key (default faultshim)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="also listen on ENDPOINT, e.g. tcp/127.0.0.1:7460, so that other tools can "
                         "connect to the shim (repeatable)")


if __name__ == "__main__":
    sys.exit(run_service("faultshim", run, extra=add_args))
