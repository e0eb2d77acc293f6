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



COLLISION_MODELS: tuple[str, ...] = typing.get_args(typing.get_type_hints(NmpcConfig)["collision"])
COLLISION_METHODS: tuple[str, ...] = typing.get_args(typing.get_type_hints(NmpcConfig)["collision_method"])


class _SetOption(argparse.Action):
    """An option that stands for ``--set planner.nmpc.<key>=VALUE`` (appended to ``set``); with
    ``const`` (a flag), the value is ``const``."""

    def __init__(self, option_strings, dest, key: str, **kw):
        self.key = key
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, value, option_string=None):
        sets = list(getattr(namespace, "set", None) or [])
        v = self.const if self.nargs == 0 else value
        namespace.set = sets + [f"planner.nmpc.{self.key}={v}"]


def add_collision_options(ap: argparse.ArgumentParser) -> None:
    """Add ``--collision simple|full``, ``--collision-method constraint|barrier`` and ``--cbf`` /
    ``--no-cbf`` to a parser that has ``--set``."""
    ap.add_argument("--collision", action=_SetOption, key="collision", choices=COLLISION_MODELS, dest="set",
                    default=argparse.SUPPRESS, metavar="{" + ",".join(COLLISION_MODELS) + "}",
                    help="self-collision model: a plane at the left foot, or 19 sphere pairs "
                         "(= --set planner.nmpc.collision=...)")
    ap.add_argument("--collision-method", action=_SetOption, key="collision_method", choices=COLLISION_METHODS,
                    dest="set", default=argparse.SUPPRESS, metavar="{" + ",".join(COLLISION_METHODS) + "}",
                    help="the collision rows (10) as QP constraints, or as a relaxed-barrier penalty in the "
                         "cost (= --set planner.nmpc.collision_method=...)")
    ap.add_argument("--cbf", action=_SetOption, key="cbf", nargs=0, const="true", dest="set",
                    default=argparse.SUPPRESS,
                    help="control barrier function (11) on the collision rows at k = 0 (= --set planner.nmpc.cbf=true)")
    ap.add_argument("--no-cbf", action=_SetOption, key="cbf", nargs=0, const="false", dest="set",
                    default=argparse.SUPPRESS, help="no CBF (= --set planner.nmpc.cbf=false)")


def add_planner_options(ap: argparse.ArgumentParser) -> None:
    """``--qp``, ``--collision``, ``--cbf`` / ``--no-cbf``."""
    add_qp_option(ap)
    add_collision_options(ap)
