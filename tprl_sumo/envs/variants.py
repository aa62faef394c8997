"""The time-period variants of the paper (how often an agent acts and what one sample is; see `envs.core`).

A light module: the trainer's config and the CLI name the variants without loading the env."""

from __future__ import annotations

__all__ = ["VARIANTS", "HELD_VARIANTS", "sim_steps_per_env_step"]

#: no-skip, period-skip: one env step = one simulation step; tprl, tprl-mean: one env step = one period of N
VARIANTS = ("no-skip", "period-skip", "tprl", "tprl-mean")
#: the variants whose env step holds the command for a whole decision period
HELD_VARIANTS = ("tprl", "tprl-mean")


def sim_steps_per_env_step(variant: str, decision_period: int) -> int:
    """Simulation steps one env step spans: N for the held variants, else 1."""
    return decision_period if variant in HELD_VARIANTS else 1
