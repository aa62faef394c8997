"""Environments: the PettingZoo core (one agent per ego), its TorchRL front ends and one recorded episode.

`make_parallel_env(scenario)` gives the PettingZoo ParallelEnv; `make_torchrl_env` / `make_multiagent_env` the
TorchRL envs; `run_episode` drives one recorded episode (evaluations, training-time recordings). The time-period
variants are named in `envs.variants`. Loaded on first use, so the light `envs.variants` does not pull SUMO in.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["VARIANTS", "EnvConfig", "TPRLParallelEnv", "make_parallel_env", "observation_size",
           "TPRLSingleAgentEnv", "make_torchrl_env", "make_multiagent_env", "run_episode", "EpisodeResult"]

_LAZY = {
    "VARIANTS": "variants",
    "EnvConfig": "core", "TPRLParallelEnv": "core", "make_parallel_env": "core", "observation_size": "core",
    "TPRLSingleAgentEnv": "torchrl_env", "make_torchrl_env": "torchrl_env", "make_multiagent_env": "torchrl_env",
    "run_episode": "episode", "EpisodeResult": "episode",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
