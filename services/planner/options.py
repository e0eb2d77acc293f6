"""The planner's own command-line options, shared by the planner service, `wbmpc run`, `wbmpc up`
and `wbmpc bench planner`."""
from __future__ import annotations

import argparse
import typing

from shared.config import NmpcConfig

QP_BACKENDS: tuple[str, ...] = typing.get_args(typing.get_type_hints(NmpcConfig)["qp_backend"])


class _QpOption(argparse.Action):
    """``--qp NAME``: the same as ``--set planner.nmpc.qp_backend=NAME`` (appended to ``set``)."""

    def __call__(self, parser, namespace, value, option_string=None):
        sets = list(getattr(namespace, "set", None) or [])
        namespace.set = sets + [f"planner.nmpc.qp_backend={value}"]


def add_qp_option(ap: argparse.ArgumentParser) -> None:
    """Add ``--qp osqp|riccati`` (the NMPC's QP backend) to a parser that has ``--set``."""
    ap.add_argument("--qp", action=_QpOption, choices=QP_BACKENDS, dest="set", default=argparse.SUPPRESS,
                    metavar="{" + ",".join(QP_BACKENDS) + "}",
                    help="the NMPC's QP backend (= --set planner.nmpc.qp_backend=...)")

