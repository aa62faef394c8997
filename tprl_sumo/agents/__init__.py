"""Training: PPO and Double DQN trainers on the TPRL envs, and loading trained policies.

`train(TrainConfig, out)` runs one training into a run directory (`tprl train`); `load_policy(path)` gives a
trained policy for evaluation, `PolicyController` drives an episode with it. Loaded on first use (torch and
SUMO load only when needed; `agents.config` stays light for the CLI).
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["TrainConfig", "load_config", "train", "load_policy", "LoadedPolicy", "PolicyController"]

__getattr__ = lazy_exports(__name__, {
    "TrainConfig": "config", "load_config": "config",
    "train": "training",  # (the module is not called `train`: that would shadow this function)
    "load_policy": "policy", "LoadedPolicy": "policy", "PolicyController": "policy",
})
