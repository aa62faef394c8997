"""`tprl plot plan`: figures for debugging and the docs."""

from __future__ import annotations

import argparse
from pathlib import Path

from tprl_sumo.cli.argtypes import positive_float
from tprl_sumo.cli.output import emit
from tprl_sumo.scenario import TRAIN_SCENARIO

__all__ = ["register"]


def cmd_plot_plan(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.planning.snapshot import plot_scenario_plan

    res = plot_scenario_plan(scenario.load(args.scenario), args.out, at=args.at, direction=args.direction)
    emit(res, args.json)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `plot` to the `tprl` subparsers."""
    plot = sub.add_parser("plot", help="figures for debugging and the docs")
    plot_sub = plot.add_subparsers(dest="plot_command", metavar="WHAT")
    plot_sub.required = True
    pp = plot_sub.add_parser("plan", help="a planned lane change: road, predictions, plan and tracked path (PNG)")
    pp.add_argument("--scenario", default=TRAIN_SCENARIO)
    pp.add_argument("--at", type=positive_float, default=20.0, help="simulated time of the command [s]")
    pp.add_argument("--direction", choices=["left", "right"], default="left")
    pp.add_argument("--out", type=Path, default=Path("plan.png"))
    pp.add_argument("--json", action="store_true")
    pp.set_defaults(func=cmd_plot_plan)
