"""`train(config, out)`: one training run into a run directory, dispatched to the PPO or Double DQN trainer.

The dispatcher lives here, above both trainers, so that they import only the harness (`training_run`,
`env_handle`, ...) and nothing imports back. Ctrl-C / SIGTERM raise KeyboardInterrupt after the envs are closed;
`checkpoints/latest.pt` (the last finished epoch) resumes the run.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.ddqn import train_ddqn
from tprl_sumo.agents.env_handle import load_trainable_scenario
from tprl_sumo.agents.ppo import train_ppo
from tprl_sumo.agents.run_dir import open_run_dir, remove_unstarted
from tprl_sumo.agents.signals import termination_as_interrupt
from tprl_sumo.agents.training_run import EpochHook

__all__ = ["train", "TRAINERS"]

TRAINERS = {"ppo": train_ppo, "ddqn": train_ddqn}


def train(config: TrainConfig, out: str | Path, resume: bool = False,
          on_epoch: EpochHook | None = None) -> dict[str, Any]:
    """Train a policy as `config` says into run directory `out` (layout: `tprl_sumo.layout.RunDir`).

    `on_epoch(row)` is called after each epoch's checkpoint; True stops the run there (`training_run`).
    Returns a summary: run dir, epochs done, last metrics row, best return, policy path, stopped_early."""
    config.validate()
    load_trainable_scenario(config)  # before the run dir is created: a bad scenario leaves nothing behind
    if config.run.ray:
        from tprl_sumo.agents.rollout_workers import check_ray_address

        check_ray_address(config.run.ray)  # so does a cluster that is not there
    existed = Path(out).exists()
    run, ckpt = open_run_dir(out, config, resume)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its per-buffer INFO lines would drown the bar
    try:
        with termination_as_interrupt():
            return TRAINERS[config.run.algo](config, run, ckpt, on_epoch)
    except BaseException:
        if ckpt is None and not run.latest.exists():
            remove_unstarted(run, existed)  # failed before the first checkpoint: leave no half-made run behind
        raise
