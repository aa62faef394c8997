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

import contextlib
import gc
import time
from collections.abc import Iterator
from typing import Protocol, cast

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv

from tprl_sumo.agents.config import COLLECTORS
from tprl_sumo.agents.env_handle import EnvHandle
from tprl_sumo.envs.torchrl_env import StepRow, TPRLSingleAgentEnv

__all__ = ["DirectCollector", "make_collector", "COLLECTORS"]


class Acting(Protocol):
    """A policy acting on one observation at a time: the action and its per-step outputs, then the batch's."""

    def act_one(self, obs: torch.Tensor) -> tuple[int, tuple[torch.Tensor, ...]]: ...

    def stack_outputs(self, steps: list[tuple[torch.Tensor, ...]]) -> dict: ...


class _TensorDictActing:
    """`act_one` / `stack_outputs` over any TensorDict policy module (e.g. DDQN's acting policy): its output
    TensorDict per step, the written keys stacked per key."""

    def __init__(self, policy: torch.nn.Module, keys: list) -> None:
        self.policy, self.keys = policy, keys
        self._td = TensorDict({}, batch_size=[])  # the policy's input, reused every step

    def act_one(self, obs: torch.Tensor) -> tuple[int, tuple[torch.Tensor, ...]]:
        self._td.set("observation", obs)
        out = self.policy(self._td)
        return int(out.get("action").reshape(-1)[0].item()), tuple(out.get(k) for k in self.keys)

    def stack_outputs(self, steps: list[tuple[torch.Tensor, ...]]) -> dict:
        return {k: torch.stack(col) for k, col in zip(self.keys, zip(*steps), strict=True)}


class DirectCollector:
    """Yields batches of `frames_per_batch` env steps of `envh`'s single-agent env acted on by `policy`.

    The interface the trainers use of TorchRL's `Collector`: `set_seed`, `reset`, iteration,
    `update_policy_weights_` (a no-op: the policy is the trainer's own module) and `shutdown`.

    A policy with `act_one(obs) -> (action, outputs)` and `stack_outputs` (`agents.ppo.SampleCategorical`) acts
    without a TensorDict or a module call per step; its forward time goes to `meter.policy_s` here (its
    forward hooks, the trainer's `PolicyTimer`, do not fire). Other policies are called as modules.
    """

    def __init__(self, envh: EnvHandle, policy: torch.nn.Module, frames_per_batch: int) -> None:
        base = envh.env.base_env
        if not isinstance(base, TPRLSingleAgentEnv):
            raise TypeError(f"DirectCollector needs one in-process TPRLSingleAgentEnv, got {type(base).__name__}")
        self.env = base
        self.meter = envh.meter
        self.policy = policy
        self.frames = int(frames_per_batch)
        # as Collector is built: one reset, one policy call on it (the outputs' keys; the same torch RNG draw)
        self._root: StepRow | None = self._reset()
        td = TensorDict({"observation": torch.from_numpy(self._root.observation)}, batch_size=[])
        with torch.no_grad():  # (as Collector: acting builds no autograd graph)
            out = self.policy(td)
        keys = [k for k in out.keys() if k != "observation"]  # what it writes: logits, action, ...
        self._timed = hasattr(policy, "act_one")
        self._acting: Acting = cast(Acting, policy) if self._timed else _TensorDictActing(policy, keys)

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
            # Python's cyclic garbage collector paused: the rows and outputs kept (~100k objects an epoch for
            # no-skip) would set off full collections over the whole process (~0.3 s each, 1-2 an epoch) and
            # young-generation passes every few hundred steps. They are freed by reference counting when
            # `_collect` returns (nothing in a rollout makes reference cycles), before collection resumes.
            with _gc_paused():
                batch = self._collect()
            yield batch

    # ----------------------------------------------------------------------------------------- rollout
    def _reset(self) -> StepRow:
        t0 = time.perf_counter()
        row = self.env.reset_row()
        self.meter.env_s += time.perf_counter() - t0
        return row

    def _collect(self) -> TensorDictBase:
        """T env steps. Every distinct row is kept once, in order (the first root, each step's next row, each
        reset's row); step t's root and next are indices into them."""
        T = self.frames
        root = self._root if self._root is not None else self._reset()
        rows = [root]
        root_at, next_at = [0] * T, [0] * T
        acted: list[tuple[torch.Tensor, ...]] = []
        env, meter, act = self.env, self.meter, self._acting.act_one
        timed, pc = self._timed, time.perf_counter
        env_s = policy_s = 0.0  # [s] added to the meter at the end (a Module: its attribute writes are slow)
        # acting builds no autograd graph (as Collector); `act_one`'s outputs are only stacked (into normal
        # tensors, outside), so they can be inference tensors: a few us less per step
        with torch.inference_mode() if timed else torch.no_grad():
            for t in range(T):
                root_at[t] = len(rows) - 1
                t0 = pc()
                action, out = act(torch.from_numpy(root.observation))
                t1 = pc()
                policy_s += t1 - t0
                acted.append(out)
                nxt = env.step_row(action)
                env_s += pc() - t1
                if meter.on_row is not None:
                    meter.on_row(nxt)
                rows.append(nxt)
                next_at[t] = len(rows) - 1
                if nxt.done:
                    root = self._reset()
                    rows.append(root)
                else:
                    root = nxt
        meter.env_s += env_s
        if timed:
            meter.policy_s += policy_s
        self._root = root
        return self._batch(rows, root_at, next_at, acted)

    def _batch(self, rows: list[StepRow], root_at: list[int], next_at: list[int],
               acted: list[tuple[torch.Tensor, ...]]) -> TensorDictBase:
        """One TensorDict [T] in `Collector`'s layout from the rows and the policy's per-step outputs."""
        T = len(root_at)
        cols = StepRow.stack(rows, with_reward=True)
        ri, ni = torch.tensor(root_at), torch.tensor(next_at)
        reward = cols.pop("reward")
        batch = TensorDict({k: v[ri] for k, v in cols.items()}, batch_size=[T])
        nxt = {k: v[ni] for k, v in cols.items()}
        nxt["reward"] = reward[ni]
        batch.set("next", TensorDict(nxt, batch_size=[T]))
        for key, value in self._acting.stack_outputs(acted).items():
            batch.set(key, value)
        return batch


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off inside (if it was on), back on after; collection resumes then."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def make_collector(envh: EnvHandle, policy: torch.nn.Module, frames_per_batch: int, kind: str = "direct"):
    """The trainers' collector: `DirectCollector` for one ego in one process when `kind` is "direct",
    else TorchRL's `Collector` (several workers or egos always use it)."""
    if kind == "direct" and envh.workers <= 1 and envh.group is None and not isinstance(envh.env.base_env,
                                                                                      ParallelEnv):
        return DirectCollector(envh, policy, frames_per_batch)
    return Collector(envh.env, policy, frames_per_batch=frames_per_batch, total_frames=-1, track_traj_ids=False,
                     auto_register_policy_transforms=False)
