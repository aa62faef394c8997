"""Greedy episodes recorded during training: every `run.record_every` epochs the latest policy drives the
training scenario once, in a child process (one SUMO per process: the training env keeps this process's
libsumo), into RUN_DIR/episodes/epoch_<K>/ (an episode directory: recording/, trace.csv, events.json,
plans.json, metrics.json, eval.json). Training goes on meanwhile; `close()` waits for the child."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.policy import PolicyController
from tprl_sumo.agents.seeding import epoch_seed
from tprl_sumo.child_process import ChildJob, start_child
from tprl_sumo.envs.episode import evaluate_episode
from tprl_sumo.layout import RunDir

__all__ = ["EpisodeRecorder", "record_policy_episode"]


def record_policy_episode(policy: Path, scenario: str, seed: int, out: Path) -> None:
    """One greedy episode of the policy in `policy` (a checkpoint or policy file) on `scenario` with `seed`,
    for the scenario's laps (1 when it sets none), into the new episode directory `out`."""
    sc = scenario_mod.load(scenario)
    sc = replace(sc, seed=seed, episode=replace(sc.episode, ego_laps=sc.episode.ego_laps or 1))
    evaluate_episode(PolicyController(policy, sc, "greedy", seed), sc, out, progress=False)


class EpisodeRecorder:
    """Records a greedy episode of `latest.pt` every `run.record_every` epochs (see the module docstring)."""

    def __init__(self, cfg: TrainConfig, run: RunDir) -> None:
        self.every = cfg.run.record_every
        self.cfg, self.run = cfg, run
        self.job: ChildJob | None = None
        self._snapshot: Path | None = None

    def __call__(self, epoch: int) -> None:
        if self.every <= 0 or epoch % self.every:
            return
        self.close()
        out = self.run.episode(epoch).root
        if out.exists():
            shutil.rmtree(out)  # a recording cut short by an interruption is redone
        out.parent.mkdir(parents=True, exist_ok=True)
        snapshot = out.parent / f".epoch_{epoch}.pt"
        shutil.copyfile(self.run.latest, snapshot)  # latest.pt moves on while the child runs
        self._snapshot = snapshot
        self.job = start_child(record_policy_episode, snapshot, self.cfg.env.scenario,
                               epoch_seed(self.cfg.run.seed, epoch), out, log=out.parent / f"epoch_{epoch}.log")

    def close(self) -> None:
        """Wait for the recording in progress, if any."""
        if self.job is not None:
            self.job.wait()
            self.job = None
        if self._snapshot is not None:
            self._snapshot.unlink(missing_ok=True)
            self._snapshot = None
