"""`tprl`: the one command line. Each command group is a module with `register(subparsers)`; handlers parse
arguments and call the library. `main` is the one entry point and the one error path: a `UserError` (bad
file, field or argument) prints its message and exits with status 2, Ctrl-C exits with 130.

(`BUNDLE/play.py`, the standalone replay player, keeps its own small parser: it must run with traci alone.)
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from tprl_sumo import __version__
from tprl_sumo.cli import bench, demo, evaluate, export, plot, replay, rules, scenario, serve, soak, sweep, train
from tprl_sumo.errors import exit_status

__all__ = ["main", "build_parser"]

#: command groups in the order `tprl --help` lists them
GROUPS = (demo, train, sweep, evaluate, soak, export, replay, scenario, rules, serve, bench, plot)


def build_parser() -> argparse.ArgumentParser:
    """The `tprl` parser with every command group registered."""
    p = argparse.ArgumentParser(prog="tprl", description="Rule-obeying lane-change agents on SUMO (TPRL).")
    p.add_argument("--version", action="version", version=f"tprl-sumo {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run `tprl ARGS`; returns the exit status."""
    args = build_parser().parse_args(argv)
    return exit_status(args.func, args)

