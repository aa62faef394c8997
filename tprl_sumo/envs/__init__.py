"""Environments: the PettingZoo core (one agent per ego) and its TorchRL front ends."""

from tprl_sumo.envs.core import VARIANTS, EnvConfig, TPRLParallelEnv, make_parallel_env, observation_size

__all__ = ["VARIANTS", "EnvConfig", "TPRLParallelEnv", "make_parallel_env", "observation_size"]
