"""`tprl demo`: the main job on defaults (train -> evaluate -> report -> replay bundle)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tprl_sumo.cli.argtypes import seed
from tprl_sumo.demo import DemoConfig

__all__ = ["register"]


def cmd_demo(args: argparse.Namespace) -> int:
    from tprl_sumo.demo import run_demo

    run_demo(DemoConfig(out=args.out, epochs=args.epochs, seed=args.seed))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `demo` to the `tprl` subparsers."""
    d = sub.add_parser("demo", help="the main job: train a TPRL agent briefly (tuned preset), evaluate, report, "
                                     "replay bundle")
    d.add_argument("--out", type=Path, default=Path("tprl-demo"))
    d.add_argument("--epochs", type=int, default=DemoConfig.epochs, help="training epochs of 20000 simulation steps")
    d.add_argument("--seed", type=seed, default=0)
    d.set_defaults(func=cmd_demo)
