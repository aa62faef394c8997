"""Environments: the PettingZoo core (one agent per ego), its TorchRL front ends and one recorded episode.

`make_parallel_env(scenario)` gives the PettingZoo ParallelEnv; `make_torchrl_env` / `make_multiagent_env` the
TorchRL envs; `evaluate_episode` drives one recorded, evaluated episode with a `Controller` (baselines:
`BaselineController`); the time-period variants are named in `envs.variants`. Loaded on first use, so the light
`envs.variants` does not pull SUMO in.
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["VARIANTS", "EnvConfig", "TPRLParallelEnv", "make_parallel_env", "observation_size",
           "TPRLSingleAgentEnv", "make_torchrl_env", "make_multiagent_env", "run_episode", "evaluate_episode",
           "EpisodeResult", "Controller", "BaselineController", "compute_metrics"]

__getattr__ = lazy_exports(__name__, {
    "VARIANTS": "variants",
    "EnvConfig": "core", "TPRLParallelEnv": "core", "make_parallel_env": "core", "observation_size": "core",
    "TPRLSingleAgentEnv": "torchrl_env", "make_torchrl_env": "torchrl_env", "make_multiagent_env": "torchrl_env",
    "run_episode": "episode", "evaluate_episode": "episode", "EpisodeResult": "episode",
    "Controller": "controllers", "BaselineController": "controllers", "compute_metrics": "metrics",
})
