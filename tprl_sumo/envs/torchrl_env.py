"""TorchRL front ends of the PettingZoo core: a single-agent `EnvBase` and the multi-agent `PettingZooWrapper`.

Single agent (one ego): keys `observation` (float32, scaled), `action` (categorical 0/1/2), `reward` (1,),
`done` / `terminated` / `truncated`, plus per-step diagnostics kept in the rollout: `rule_reward` (one entry
per scenario rule, this step's sum), `progress` [m], `emergency_brakes`, `refused`, `sim_steps`.

Several cores: `make_torchrl_env(..., workers=W)` returns a TorchRL `ParallelEnv` of W single-agent envs, one
SUMO per worker process (libsumo allows one simulation per process).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.envs.core import AgentStep, TPRLParallelEnv, make_parallel_env, observation_size
from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import N_COMMANDS
from tprl_sumo.scenario import Scenario

__all__ = ["StepRow", "TPRLSingleAgentEnv", "make_torchrl_env", "make_multiagent_env"]


#: StepRow's (1,)-shaped entries: float32 and bool
_FLOAT1 = ("progress", "emergency_brakes", "sim_steps")
_BOOL1 = ("refused", "done", "terminated", "truncated")


class StepRow(NamedTuple):
    """One env step's values for the single-agent keys, as NumPy arrays and Python numbers.

    The single source of the TorchRL env's per-step fields: `tensors()` for its TensorDicts, `stack` for a
    whole rollout at once (`agents.direct_collector`). `reward` is 0 for a reset row (which has none). A named
    tuple: no-skip makes 20000 an epoch, and `stack` reads its columns with one zip.
    """

    observation: np.ndarray  # float32 (n_obs,), scaled
    rule_reward: np.ndarray  # float32 (max(n_rules, 1),), this step's sum per rule
    progress: float  # [m]
    emergency_brakes: float
    refused: bool
    sim_steps: float
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    @classmethod
    def of(cls, obs: np.ndarray, info: dict, reward: float = 0.0, terminated: bool = False,
           truncated: bool = False) -> StepRow:
        rule = np.asarray([float(x) for x in info["rule_reward"]] or [0.0], dtype=np.float32)
        return cls(np.asarray(obs, dtype=np.float32), rule, float(info.get("progress", 0.0)),
                   float(info.get("emergency_brakes", 0)), bool(info.get("refused", False)),
                   float(info.get("sim_steps", 0)), reward, terminated, truncated)

    @classmethod
    def of_step(cls, step: AgentStep) -> StepRow:
        """The row of the core's `step_agent` result: the values `of` makes of `step`'s dicts."""
        rule = np.asarray(step.rule_reward or [0.0], dtype=np.float32)
        return cls(step.observation, rule, float(step.progress), float(step.emergency_brakes), bool(step.refused),
                   float(step.sim_steps), float(step.reward), bool(step.terminated), bool(step.truncated))

    def tensors(self) -> dict[str, torch.Tensor]:
        """The fields as the env's tensors (no reward): float32 vectors and (1,) float32 / bool entries."""
        out = {"observation": torch.from_numpy(self.observation), "rule_reward": torch.from_numpy(self.rule_reward)}
        for k in _FLOAT1:
            out[k] = torch.tensor([getattr(self, k)], dtype=torch.float32)
        for k in _BOOL1:
            out[k] = torch.tensor([getattr(self, k)], dtype=torch.bool)
        return out

    @classmethod
    def stack(cls, rows: list[StepRow], with_reward: bool = False) -> dict[str, torch.Tensor]:
        """The fields of `rows` stacked along a new first axis [T, ...] as `tensors()` would make them (and the
        reward, float32 [T, 1], when `with_reward`)."""
        cols = dict(zip(cls._fields, zip(*rows), strict=True))
        cols["done"] = tuple(a or b for a, b in zip(cols["terminated"], cols["truncated"], strict=True))
        out = {"observation": torch.from_numpy(np.stack(cols["observation"])),
               "rule_reward": torch.from_numpy(np.stack(cols["rule_reward"]))}
        for keys, dtype in ((_FLOAT1 + (("reward",) if with_reward else ()), np.float32),
                            (_BOOL1, np.bool_)):
            for k in keys:
                out[k] = torch.from_numpy(np.array(cols[k], dtype=dtype).reshape(-1, 1))
        return out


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

    def reset_row(self) -> StepRow:
        """Reset (seeded by the last `set_seed`, then unseeded) and return the first step's values."""
        obs, infos = self.pz.reset(seed=self._seed)
        self._seed = None
        return StepRow.of(obs[self.agent], infos[self.agent])

    def step_row(self, action: int) -> StepRow:
        """One env step of the core with `action`; its values as plain arrays (no tensors)."""
        return StepRow.of_step(self.pz.step_agent(self.agent, action))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        return TensorDict(self.reset_row().tensors(), batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        row = self.step_row(int(tensordict.get("action").reshape(-1)[0].item()))
        out = row.tensors()
        out["reward"] = torch.tensor([row.reward], dtype=torch.float32)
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

