"""Training: PPO and Double DQN trainers on the TPRL envs, the run directory, and loading trained policies.

`train(TrainConfig, out)` runs one training into a run directory; `load_policy(path)` gives a greedy policy for
evaluation; `bench_train()` times one epoch. Command line: `tprl train`, `tprl bench train`.
"""

from tprl_sumo.agents.config import TrainConfig, load_config
from tprl_sumo.agents.policy import LoadedPolicy, load_policy

__all__ = ["TrainConfig", "load_config", "train", "load_policy", "LoadedPolicy", "bench_train"]


def train(*args, **kwargs):
    """See `tprl_sumo.agents.run.train` (imported lazily: torchrl and SUMO load only when training)."""
    from tprl_sumo.agents.run import train as _train

    return _train(*args, **kwargs)


def bench_train(**kwargs):
    """See `tprl_sumo.agents.bench.bench_train`."""
    from tprl_sumo.agents.bench import bench_train as _bench

    return _bench(**kwargs)
