"""An epoch's rollout from one in-process single-agent env without TorchRL's per-step TensorDicts.

TorchRL's `Collector` builds, per env step, the env's output TensorDict, a transform pass, the step_mdp
shuffle and the policy's TensorDict: about 0.5 ms a step, as much as the SUMO world itself. That is noise for
tprl (67 env steps an epoch) and half the epoch for no-skip (20000). `DirectCollector` runs the same env
(`TPRLSingleAgentEnv`'s core, its `step_row`) and the same policy module, stores each step's values in plain
arrays and builds the batch TensorDict once per batch.

The batch equals the one `Collector` yields for the same env, policy, seed and torch RNG state: the same keys,
shapes, dtypes and values (root = the values before the action, `next` = after it; after a done the root is
the reset's), the same policy calls in the same order (so the same sampled actions; like `Collector` it
resets and calls the policy once when it is built), resets at the same steps. `tests/test_direct_collector.py`
checks it against `Collector` value by value.

Used by the trainers for one ego and one worker (`make_collector`); several workers or egos go through
TorchRL's `Collector` over a `ParallelEnv` / `PettingZooWrapper`.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv

from tprl_sumo.agents.config import COLLECTORS
from tprl_sumo.agents.env_handle import EnvHandle
from tprl_sumo.envs.torchrl_env import StepRow, TPRLSingleAgentEnv

__all__ = ["DirectCollector", "make_collector", "COLLECTORS"]


class DirectCollector:
    """Yields batches of `frames_per_batch` env steps of `envh`'s single-agent env acted on by `policy`.

    The interface the trainers use of TorchRL's `Collector`: `set_seed`, `reset`, iteration,
    `update_policy_weights_` (a no-op: the policy is the trainer's own module) and `shutdown`.
    """

    def __init__(self, envh: EnvHandle, policy: torch.nn.Module, frames_per_batch: int) -> None:
        base = envh.env.base_env
        if not isinstance(base, TPRLSingleAgentEnv):
            raise TypeError(f"DirectCollector needs one in-process TPRLSingleAgentEnv, got {type(base).__name__}")
        self.env = base
        self.meter = envh.meter
        self.policy = policy
        self.frames = int(frames_per_batch)
        self._td = TensorDict({}, batch_size=[])  # the policy's input, reused every step
        # as Collector is built: one reset, one policy call on it (the outputs' keys; the same torch RNG draw)
        self._root: StepRow | None = self._reset()
        self._td.set("observation", torch.from_numpy(self._root.observation))
        with torch.no_grad():  # (as Collector: acting builds no autograd graph)
            out = self.policy(self._td)
        self._keys = [k for k in out.keys() if k != "observation"]  # what it writes: logits, action, ...

    # ------------------------------------------------------------------------------------ Collector API
    def set_seed(self, seed: int) -> None:
        """The seed of the next reset (then unseeded resets continue the env's own stream), as `Collector`."""
        self.env.set_seed(int(seed))

    def reset(self) -> None:
        """Start the next batch from a fresh reset."""
        self._root = self._reset()

    def update_policy_weights_(self) -> None:
        """Nothing to send: the policy acting here is the trainer's own module."""

    def shutdown(self) -> None:
        self._root = None

    def __iter__(self) -> Iterator[TensorDictBase]:
        while True:
            yield self._collect()

    # ----------------------------------------------------------------------------------------- rollout
    def _reset(self) -> StepRow:
        t0 = time.perf_counter()
        row = self.env.reset_row()
        self.meter.env_s += time.perf_counter() - t0
        return row

    def _collect(self) -> TensorDictBase:
        T = self.frames
        roots: list[StepRow] = []
        nexts: list[StepRow] = []
        acted: list[dict[str, torch.Tensor]] = []
        td, env, meter = self._td, self.env, self.meter
        root = self._root if self._root is not None else self._reset()
        keys = self._keys
        for _ in range(T):
            td.set("observation", torch.from_numpy(root.observation))
            with torch.no_grad():
                out = self.policy(td)
            action = int(out.get("action").reshape(-1)[0].item())
            acted.append({k: out.get(k) for k in keys})
            t0 = time.perf_counter()
            nxt = env.step_row(action)
            meter.env_s += time.perf_counter() - t0
            if meter.on_row is not None:
                meter.on_row(nxt)
            roots.append(root)
            nexts.append(nxt)
            root = self._reset() if nxt.done else nxt
        self._root = root
        return self._batch(roots, nexts, acted)

    def _batch(self, roots: list[StepRow], nexts: list[StepRow],
               acted: list[dict[str, torch.Tensor]]) -> TensorDictBase:
        """One TensorDict [T] in `Collector`'s layout from the per-step rows."""
        T = len(roots)
        batch = TensorDict(StepRow.stack(roots), batch_size=[T])
        nxt = StepRow.stack(nexts)
        nxt["reward"] = torch.from_numpy(np.array([[r.reward] for r in nexts], dtype=np.float32))
        batch.set("next", TensorDict(nxt, batch_size=[T]))
        for key in acted[0]:
            batch.set(key, torch.stack([a[key] for a in acted]))
        return batch


def make_collector(envh: EnvHandle, policy: torch.nn.Module, frames_per_batch: int, kind: str = "direct"):
    """The trainers' collector: `DirectCollector` for one ego in one process when `kind` is "direct",
    else TorchRL's `Collector` (several workers or egos always use it)."""
    if kind == "direct" and envh.workers <= 1 and envh.group is None and not isinstance(envh.env.base_env,
                                                                                      ParallelEnv):
        return DirectCollector(envh, policy, frames_per_batch)
    return Collector(envh.env, policy, frames_per_batch=frames_per_batch, total_frames=-1, track_traj_ids=False,
                     auto_register_policy_transforms=False)
