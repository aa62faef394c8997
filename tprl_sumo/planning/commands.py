"""The vocabulary between a high-level policy and the ego driver: commands (the RL action space) and the
reasons a command can be refused. A light module: policies, envs, trainers and the CLI use it without loading
the planner."""

from __future__ import annotations

from enum import Enum, IntEnum

__all__ = ["Command", "N_COMMANDS", "Outcome", "Refusal", "REFUSAL_CODES"]


class Command(IntEnum):
    """High-level actions (the RL action space)."""

    STAY = 0
    LEFT = 1
    RIGHT = 2


#: size of the action space (stay, change left, change right)
N_COMMANDS = len(Command)


class _Text(str, Enum):
    """A str-valued enum that prints as its value (JSON, CSV, f-strings and dict keys see the plain text)."""

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, format_spec: str) -> str:
        return str.__format__(self, format_spec)


class Outcome(_Text):
    """A command the driver took: a lane change started, or nothing to do."""

    ACCEPTED = "accepted"
    STAY = "stay"


class Refusal(_Text):
    """Why a lane-change command was refused (by the driver's quick checks or by the planner)."""

    EXECUTING = "trajectory executing"  # a lane change is already under way
    NO_LANE = "no lane on that side"
    UNSAFE = "unsafe"  # a vehicle alongside, or the start state already breaks the safe gap
    NO_PATH = "no path"  # the search space holds no collision-free lane change
    TIMEOUT = "timeout"  # the planner's work budget ran out
    OFF_ROAD = "off road"  # the start footprint is outside the road


#: refusal codes in the env's infos["refusal"] (0 = not refused)
REFUSAL_CODES: dict[str, int] = {r.value: i for i, r in enumerate(Refusal, start=1)}
