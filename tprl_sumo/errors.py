"""Exceptions of tprl-sumo. The CLI turns `UserError` subclasses into a message and exit status 2."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any


class UserError(Exception):
    """Bad input from the user (file, field, argument): printed without a traceback, exit status 2."""


class ScenarioError(UserError, ValueError):
    """A scenario file failed validation; carries every problem found in one pass.

    Each problem is a line `FILE: field.path: message (got value)`.
    """

    def __init__(self, path: str, problems: Sequence[tuple[str, str]]) -> None:
        self.path = str(path)
        self.problems = list(problems)
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        return [f"{self.path}: {field}: {msg}" if field else f"{self.path}: {msg}" for field, msg in self.problems]


class SimulationError(RuntimeError):
    """SUMO could not be started or driven as asked (e.g. a second simulation in one process)."""


class DisplayError(UserError, RuntimeError):
    """A GUI was requested but there is no X display."""


def exit_status(fn: Callable[..., Any], *args: Any) -> int:
    """Run a command function the CLI way: its int result, or 2 with the message for a UserError (no
    traceback), or 130 on Ctrl-C."""
    try:
        return int(fn(*args) or 0)
    except UserError as exc:
        print(f"tprl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tprl: interrupted", file=sys.stderr)
        return 130
