"""The trainer-independent side of a training run, one object both trainers use: counters, metrics.csv,
checkpoints, recorded episodes, the progress bar, and the end of every epoch and of the run.

A trainer builds its env, models, collector, loss and optimiser, then::

    book = TrainingRun(cfg, run, envh, ckpt, acting=policy, total_sim_steps=..., cleanup=cleanup)
    ... load the trainer's module states from `ckpt` ...
    book.start(state)                  # epoch-0 checkpoint (fresh) or the RNG states restored (resume)
    while book.epochs_left():
        epoch = book.begin_epoch()
        ... collect (time it into t_collect), update (t_update), book.counters.grad_steps += ...
        book.end_epoch(stats, env_steps, t_collect, t_update, algo_columns)
    return book.finish(record())

`on_epoch` (optional, `train(..., on_epoch=...)`) is called with each epoch's metrics row once that epoch is
checkpointed; returning True ends the run there, as if it were the last epoch (the final policy is written,
the run dir is complete and resumable). `tprl sweep` reports its trials' epochs to Optuna and prunes this way.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from tprl_sumo.agents.checkpoint import atomic_torch_save, make_checkpoint
from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.env_handle import EnvHandle
from tprl_sumo.agents.metrics_log import MetricsLog
from tprl_sumo.agents.progress import Progress, summary_line
from tprl_sumo.agents.recording import EpisodeRecorder
from tprl_sumo.agents.seeding import restore_rng
from tprl_sumo.agents.signals import deferred_interrupts
from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.layout import RunDir

__all__ = ["Counters", "EpochHook", "PolicyTimer", "TrainingRun"]

#: called with each finished epoch's metrics row; True = stop the run after this epoch
EpochHook = Callable[[dict[str, Any]], bool]


def _version() -> str:
    from tprl_sumo import __version__

    return __version__


@dataclass
class Counters:
    """Cumulative counters kept in checkpoints."""

    epoch: int = 0
    sim_steps: int = 0
    env_steps: int = 0
    episodes: int = 0
    grad_steps: int = 0
    best_return: float = float("-inf")
    wall_s: float = 0.0

    def state(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_state(cls, d: dict[str, Any]) -> Counters:
        return cls(**d)

    def improves(self, ep_return: float) -> bool:
        """Record `ep_return` if it is the best so far (epochs that finished no episode don't count): best.pt
        is the epoch with the highest mean episode return."""
        if math.isnan(ep_return) or ep_return <= self.best_return:
            return False
        self.best_return = ep_return
        return True


class PolicyTimer:
    """Wall time spent in the acting policy's forward [s] (forward hooks on the actor module)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.s = 0.0
        self._t0 = 0.0
        module.register_forward_pre_hook(self._pre)
        module.register_forward_hook(self._post)

    def _pre(self, *args: Any) -> None:
        self._t0 = time.perf_counter()

    def _post(self, *args: Any) -> None:
        self.s += time.perf_counter() - self._t0


class TrainingRun:
    """Counters, metrics log, checkpoints, recorder and progress of one run (see the module docstring).

    `cleanup` (the trainer's ExitStack) closes the log, the bar and the recorder, also on errors and Ctrl-C.
    `on_epoch`: see the module docstring.
    """

    def __init__(self, cfg: TrainConfig, run: RunDir, envh: EnvHandle, ckpt: dict[str, Any] | None, *,
                 acting: torch.nn.Module, total_sim_steps: int, cleanup: contextlib.ExitStack,
                 on_epoch: EpochHook | None = None) -> None:
        self.cfg, self.run, self.envh, self._ckpt = cfg, run, envh, ckpt
        self._on_epoch = on_epoch
        self.stopped_early = False
        self.counters = Counters.from_state(ckpt["counters"]) if ckpt is not None else Counters()
        self.log = MetricsLog(run, envh.rule_names, cfg.run.tensorboard)
        cleanup.callback(self.log.close)
        self.log.truncate(self.counters.epoch)  # rows of an epoch cut short by a kill are dropped
        self.progress = Progress(cfg.run.progress, total=total_sim_steps, initial=self.counters.sim_steps,
                                 envh=envh)
        cleanup.callback(self.progress.close)
        self.recorder = EpisodeRecorder(cfg, run)
        cleanup.callback(self.recorder.close)
        self.policy_time = PolicyTimer(acting)
        self._state: Callable[[], dict[str, Any]] | None = None
        #: where this epoch's samples came from: distinct Ray node ids of the rollout workers, or 'local'
        self.collector_nodes = "local"
        self._t_start = 0.0

    def checkpoint(self, modules: dict[str, Any], policy: dict[str, Any]) -> dict[str, Any]:
        """The checkpoint of the current state: the trainer's `modules` and policy record, counters, RNG."""
        return make_checkpoint(epoch=self.counters.epoch, counters=self.counters.state(),
                               config=self.cfg.to_dict(), modules=modules, policy=policy)

    def start(self, state: Callable[[], dict[str, Any]]) -> None:
        """Begin the run; `state()` gives the checkpoint dict (called after the counters moved). A fresh run
        writes the epoch-0 checkpoint (resumable from the very start); a resumed run restores the RNG states,
        last, after the trainer loaded its modules."""
        self._state = state
        if self._ckpt is None:
            atomic_torch_save(state(), self.run.latest)
        else:
            restore_rng(self._ckpt["rng"])

    def epochs_left(self) -> bool:
        return not self.stopped_early and self.counters.epoch < self.cfg.run.epochs

    def begin_epoch(self) -> int:
        """Start the next epoch's clock and meters; its 1-based index."""
        epoch = self.counters.epoch + 1
        self._t_start = time.perf_counter()
        self.progress.new_epoch(epoch)
        self.envh.meter.env_s, self.envh.meter.policy_s, self.policy_time.s = 0.0, 0.0, 0.0
        return epoch

    def end_epoch(self, stats: dict[str, Any], env_steps: int, t_collect: float, t_update: float,
                  algo_columns: dict[str, Any]) -> dict[str, Any]:
        """Advance the counters, write the metrics row (common columns, `algo_columns`, timings [s]) and the
        checkpoints, record an episode when due, print the summary line. Returns the row."""
        assert self._state is not None, "call start() first"
        c, envh = self.counters, self.envh
        c.epoch += 1
        c.sim_steps += stats["epoch_sim_steps"]
        c.env_steps += env_steps
        c.episodes += stats["episodes"]
        t_epoch = time.perf_counter() - self._t_start
        c.wall_s += t_epoch
        row = {"epoch": c.epoch, "sim_steps": c.sim_steps, "env_steps": c.env_steps,
               "episodes_total": c.episodes, **{k: v for k, v in stats.items() if k != "epoch_sim_steps"},
               **algo_columns, "grad_steps": c.grad_steps,
               "collector_nodes": self.collector_nodes,
               "time_env_s": envh.meter.env_s, "time_policy_s": self.policy_time.s + envh.meter.policy_s,
               "time_collect_s": t_collect,
               "time_update_s": t_update, "time_epoch_s": t_epoch, "wall_s": c.wall_s}
        improved = c.improves(stats["ep_return"])
        ckpt = self._state()
        # metrics row first, then latest.pt (and best.pt), all with interrupts held: a kill leaves a consistent
        # pair (on resume, rows beyond the checkpoint's epoch are dropped)
        with deferred_interrupts():
            self.log.append(row)
            atomic_torch_save(ckpt, self.run.latest)
            if improved or not self.run.best.exists():
                atomic_torch_save(ckpt, self.run.best)
        self.recorder(c.epoch)
        if self.progress.bar is not None:
            self.progress.bar.write(summary_line(row, envh.rule_names))
        if self._on_epoch is not None and self._on_epoch(row) and self.epochs_left():
            self.stopped_early = True
        return row

    def finish(self, policy_record: dict[str, Any]) -> dict[str, Any]:
        """Write the final policy (for `load_policy`) and RUN_DIR/summary.json; return the trainer's summary."""
        c, r = self.counters, self.cfg.run
        atomic_torch_save(policy_record, self.run.policy)
        workers = r.collectors or (self.cfg.env.workers if self.cfg.env.workers > 1 else 0)
        summary = {"run_dir": str(self.run.root), "algo": r.algo, "variant": self.cfg.env.variant,
                   "scenario": self.envh.scenario_name, "seed": r.seed,
                   "epochs": c.epoch, "sim_steps": c.sim_steps, "env_steps": c.env_steps, "episodes": c.episodes,
                   "best_return": c.best_return,
                   # the epochs' wall time summed over every session of the run (resumes included) [s]
                   "train_wall_s": round(c.wall_s, 1),
                   # busy processes: the trainer plus its rollout / env worker processes (one SUMO each, one
                   # thread each), i.e. the cores one training keeps busy
                   "processes": 1 + workers, "torch_threads": r.torch_threads, "cpus_on_machine": os.cpu_count(),
                   "version": _version(), "policy": str(self.run.policy), "stopped_early": self.stopped_early}
        atomic_write_text(self.run.summary, json.dumps(summary, indent=1))
        return summary | {"last": self.log.read()[-1] if c.epoch else {}}
