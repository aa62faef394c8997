"""argparse value types shared by the `tprl` subcommands: the message says what was expected and what came."""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["positive_float", "int_at_least", "seed"]


def positive_float(text: str) -> float:
    """A number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def int_at_least(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An integer in [lo, hi) (no upper bound when hi is None)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v >= hi):
            bound = f">= {lo}" if hi is None else f"in [{lo}, {hi})"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text!r}")
        return v

    return parse


#: a seed for Python, NumPy, torch and SUMO: an integer in [0, 2^31)
seed = int_at_least(0, 2**31)
