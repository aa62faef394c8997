"""The training env as the trainers see it: built from a TrainConfig (single agent, several egos, worker
processes), wrapped in a meter that times env steps and feeds the progress bar."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase, ParallelEnv, Transform, TransformedEnv

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.signals import workers_ignore_sigint
from tprl_sumo.envs.torchrl_env import StepRow
from tprl_sumo.envs.variants import sim_steps_per_env_step
from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import N_COMMANDS
from tprl_sumo.scenario import Scenario

__all__ = ["StepMeter", "EnvHandle", "build_env", "load_trainable_scenario"]


class StepMeter(Transform):
    """Pass-through transform in the trainer process: times env steps and resets [s], counts simulation
    steps and feeds the progress bar (`on_step(td, next_td)`; `agents.direct_collector`, which steps the env
    without TensorDicts, adds to `env_s` itself and calls `on_row(row)`)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.env_s = 0.0
        self._t0 = 0.0
        self.on_step: Callable[[TensorDictBase, TensorDictBase], None] | None = None
        self.on_row: Callable[[StepRow], None] | None = None
        #: rollout workers (agents.rollout_workers) report their env and policy time here, and their batch
        self.policy_s = 0.0
        self.on_batch: Callable[[TensorDictBase], None] | None = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t0 = time.perf_counter()
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.env_s += time.perf_counter() - self._t0
        if self.on_step is not None:
            self.on_step(tensordict, next_tensordict)
        return next_tensordict

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        self._t0 = time.perf_counter()
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.env_s += time.perf_counter() - self._t0
        return tensordict_reset


class _MultiAgentFactory:
    """Picklable constructor of the multi-agent env for ParallelEnv workers."""

    def __init__(self, scenario: Any, overrides: dict[str, Any]) -> None:
        self.scenario, self.overrides = scenario, overrides

    def __call__(self) -> EnvBase:
        from tprl_sumo.envs.torchrl_env import make_multiagent_env

        return make_multiagent_env(self.scenario, **self.overrides)


@dataclass
class EnvHandle:
    """The training env and what the trainers need to know about it.

    Single agent: keys at the root (`observation`, `action`, `reward`, infos `rule_reward`, `sim_steps`, ...).
    Multi-agent: the PettingZooWrapper group (`("ego", "observation")`, infos under `("ego", "info", ...)`);
    a sample counts only where the agent is alive (`mask`) and active (departed, laps not done).
    """

    env: TransformedEnv
    meter: StepMeter
    group: str | None
    n_agents: int
    workers: int
    obs_size: int
    rule_names: list[str]
    scenario_name: str
    sim_per_env_step: int
    action_spec: Categorical = field(default_factory=lambda: Categorical(n=N_COMMANDS, shape=(), dtype=torch.int64))

    def key(self, name: str) -> str | tuple[str, ...]:
        return name if self.group is None else (self.group, name)

    def info_key(self, name: str) -> str | tuple[str, ...]:
        return name if self.group is None else (self.group, "info", name)

    def frames_per_epoch(self, steps_per_epoch: int, multiple: int = 1) -> int:
        """Env steps (collector frames) of an epoch: ceil(sim steps / sim steps per env step), rounded up to a
        multiple of workers x `multiple` rows."""
        frames = math.ceil(steps_per_epoch / self.sim_per_env_step)
        unit = self.workers * multiple
        return max(unit, math.ceil(frames / unit) * unit)

    @property
    def collection_action_spec(self):
        spec = self.env.full_action_spec
        return spec[self.group, "action"] if self.group is not None else spec["action"]

    def close(self) -> None:
        with contextlib.suppress(Exception):  # (`is_closed` is True for a running non-batched env: don't ask)
            self.env.close(raise_if_closed=False)


def load_trainable_scenario(cfg: TrainConfig) -> Scenario:
    """The scenario of `cfg`, loaded and checked for trainability (UserError otherwise)."""
    path = scenario_mod.resolve_path(cfg.env.scenario)
    if not path.is_file():
        raise UserError(f"env.scenario: {cfg.env.scenario} is not a file or a built-in scenario")
    sc = scenario_mod.load(path)
    if not sc.egos:
        raise UserError(f"env.scenario: {path} has no ego vehicle to train")
    prefixes = sorted({v.id.rsplit("_", 1)[0] for v in sc.egos})  # how PettingZooWrapper groups agents
    if len(sc.egos) > 1 and len(prefixes) != 1:
        raise UserError(f"env.scenario: the egos of {path} form the groups {prefixes}; the shared-weight "
                        f"trainer needs one group (ids <prefix>_<i>, e.g. ego_0, ego_1)")
    return sc


def build_env(cfg: TrainConfig) -> EnvHandle:
    """The env of a config: one ego -> `make_torchrl_env(workers=W)`; several -> the PettingZooWrapper env
    (in a ParallelEnv for W > 1). Wrapped in a StepMeter."""
    from tprl_sumo.envs.core import EnvConfig, observation_size
    from tprl_sumo.envs.torchrl_env import make_multiagent_env, make_torchrl_env

    e = cfg.env
    path = e.scenario
    sc = load_trainable_scenario(cfg)
    overrides: dict[str, Any] = dict(variant=e.variant, gamma=e.period_gamma, observation=e.observation,
                                     randomize=e.randomize)
    if e.max_episode_time > 0:
        overrides["max_time"] = e.max_episode_time
    n_agents = len(sc.egos)
    rule_names = [r.name for r in sc.rules]
    base: EnvBase | None = None
    try:
        with workers_ignore_sigint():
            if n_agents == 1:
                base = make_torchrl_env(sc, workers=e.workers, **overrides)
                group = None
            else:
                if e.workers > 1:
                    base = ParallelEnv(e.workers, _MultiAgentFactory(sc, overrides))
                else:
                    base = make_multiagent_env(sc, **overrides)
                groups = _groups_of(base)  # (not `group_map`: a ParallelEnv forwards attributes to its workers)
                if len(groups) != 1:
                    raise UserError(f"env.scenario: the egos of {path} form the groups {groups}; the "
                                    f"shared-weight trainer needs one group")
                group = groups[0]
            meter = StepMeter()
            env = TransformedEnv(base, meter)
            if isinstance(base, ParallelEnv) and base.is_closed:
                base.start()  # start the workers now, while SIGINT is ignored
    except BaseException:
        if base is not None:
            with contextlib.suppress(Exception):
                base.close(raise_if_closed=False)
        raise
    # with rollout workers the env here is only the specs' source; a batch has one row per worker
    return EnvHandle(env=env, meter=meter, group=group, n_agents=n_agents,
                     workers=cfg.run.collectors or e.workers,
                     obs_size=observation_size(EnvConfig(observation=e.observation)), rule_names=rule_names,
                     scenario_name=sc.name, sim_per_env_step=sim_steps_per_env_step(e.variant, sc.decision_period))


def _groups_of(env: EnvBase) -> list[str]:
    """Agent groups of a (batched) multi-agent env: the top-level keys of its action spec."""
    return [k for k in env.full_action_spec.keys() if isinstance(k, str)]
