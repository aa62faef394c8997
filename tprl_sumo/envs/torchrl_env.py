"""TorchRL front ends of the PettingZoo core: a single-agent `EnvBase` and the multi-agent `PettingZooWrapper`.

Single agent (one ego): keys `observation` (float32, scaled), `action` (categorical 0/1/2), `reward` (1,),
`done` / `terminated` / `truncated`, plus per-step diagnostics kept in the rollout: `rule_reward` (one entry
per scenario rule, this step's sum), `progress` [m], `emergency_brakes`, `refused`, `sim_steps`.

Several cores: `make_torchrl_env(..., workers=W)` returns a TorchRL `ParallelEnv` of W single-agent envs, one
SUMO per worker process (libsumo allows one simulation per process).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.envs.core import TPRLParallelEnv, make_parallel_env, observation_size
from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import N_COMMANDS
from tprl_sumo.scenario import Scenario

__all__ = ["TPRLSingleAgentEnv", "make_torchrl_env", "make_multiagent_env"]


class TPRLSingleAgentEnv(EnvBase):
    """One ego of a scenario as a TorchRL environment (the others, if any, must not be egos)."""

    def __init__(self, scenario: str | Path | Scenario, device: str = "cpu", **overrides: Any) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.pz: TPRLParallelEnv = make_parallel_env(scenario, **overrides)
        if len(self.pz.possible_agents) != 1:
            raise UserError(
                f"scenario {self.pz.scenario.name!r} has {len(self.pz.possible_agents)} egos; the single-agent env "
                f"needs exactly one (use make_multiagent_env for several)"
            )
        self.agent = self.pz.possible_agents[0]
        self.rule_names = [r.name for r in self.pz.scenario.rules]
        n_obs = observation_size(self.pz.config)
        n_rules = max(len(self.rule_names), 1)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n_obs,), dtype=torch.float32, device=device),
            rule_reward=Unbounded(shape=(n_rules,), dtype=torch.float32, device=device),
            progress=Unbounded(shape=(1,), dtype=torch.float32, device=device),
            emergency_brakes=Unbounded(shape=(1,), dtype=torch.float32, device=device),
            refused=Binary(n=1, shape=(1,), dtype=torch.bool, device=device),
            sim_steps=Unbounded(shape=(1,), dtype=torch.float32, device=device),
            shape=(),
        )
        self.action_spec = Categorical(n=N_COMMANDS, shape=(), dtype=torch.int64, device=device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            done=Binary(n=1, shape=(1,), dtype=torch.bool, device=device),
            terminated=Binary(n=1, shape=(1,), dtype=torch.bool, device=device),
            truncated=Binary(n=1, shape=(1,), dtype=torch.bool, device=device),
            shape=(),
        )
        self._seed: int | None = None

    def _fields(self, obs: np.ndarray, info: dict) -> dict[str, torch.Tensor]:
        rule = [float(x) for x in info["rule_reward"]] or [0.0]
        return {
            "observation": torch.as_tensor(obs, dtype=torch.float32, device=self.device),
            "rule_reward": torch.tensor(rule, dtype=torch.float32, device=self.device),
            "progress": torch.tensor([float(info.get("progress", 0.0))], dtype=torch.float32, device=self.device),
            "emergency_brakes": torch.tensor([float(info.get("emergency_brakes", 0))], dtype=torch.float32,
                                             device=self.device),
            "refused": torch.tensor([bool(info.get("refused", False))], dtype=torch.bool, device=self.device),
            "sim_steps": torch.tensor([float(info.get("sim_steps", 0))], dtype=torch.float32, device=self.device),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        obs, infos = self.pz.reset(seed=self._seed)
        self._seed = None
        out = self._fields(obs[self.agent], infos[self.agent])
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        out.update(done=false.clone(), terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = int(tensordict.get("action").reshape(-1)[0].item())
        obs, rew, term, trunc, infos = self.pz.step({self.agent: action})
        a = self.agent
        out = self._fields(obs[a], infos[a])
        t, u = bool(term[a]), bool(trunc[a])
        out.update(
            reward=torch.tensor([rew[a]], dtype=torch.float32, device=self.device),
            done=torch.tensor([t or u], device=self.device),
            terminated=torch.tensor([t], device=self.device),
            truncated=torch.tensor([u], device=self.device),
        )
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.pz.close()
        super().close(raise_if_closed=raise_if_closed)


def make_torchrl_env(scenario: str | Path | Scenario, workers: int = 1, **overrides: Any) -> EnvBase:
    """Single-agent TorchRL env; with workers > 1 a `ParallelEnv` with one SUMO per worker process."""
    if workers <= 1:
        return TPRLSingleAgentEnv(scenario, **overrides)
    from torchrl.envs import ParallelEnv

    sc = scenario if isinstance(scenario, Scenario) else scenario_mod.load(scenario)
    return ParallelEnv(workers, _EnvFactory(sc, overrides))


class _EnvFactory:
    """Picklable constructor for worker processes."""

    def __init__(self, scenario: Scenario, overrides: dict[str, Any]) -> None:
        self.scenario, self.overrides = scenario, overrides

    def __call__(self) -> TPRLSingleAgentEnv:
        return TPRLSingleAgentEnv(self.scenario, **self.overrides)


def make_multiagent_env(scenario: str | Path | Scenario, **overrides: Any):
    """The multi-agent TorchRL env: `PettingZooWrapper(use_mask=True)` around the PettingZoo core.

    Agents are grouped by the prefix of their ids before the last '_' (`ego_0`, `ego_1` -> group `ego`).
    """
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    pz = make_parallel_env(scenario, **overrides)
    return PettingZooWrapper(env=pz, use_mask=True, categorical_actions=True, return_state=False)

