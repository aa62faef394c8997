"""The training progress bar (tqdm over simulation steps) and the one-line summary of each epoch above it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from tprl_sumo.agents.env_handle import EnvHandle
from tprl_sumo.envs.torchrl_env import StepRow

__all__ = ["Progress", "summary_line"]


class Progress:
    """tqdm bar over simulation steps; the postfix shows the last finished episode's return and the epoch."""

    def __init__(self, enabled: bool, total: int, initial: int, envh: EnvHandle) -> None:
        self.bar = None
        self.envh = envh
        self._ret = np.zeros(max(envh.workers, 1))
        self.last_return = float("nan")
        self.epoch = 0
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="sim step", unit_scale=True, dynamic_ncols=True,
                            smoothing=0.05)
            envh.meter.on_step = self._on_step
            envh.meter.on_row = self._on_row
            envh.meter.on_batch = self._on_batch

    def _on_step(self, td: TensorDictBase, nxt: TensorDictBase) -> None:
        e = self.envh
        if e.group is None:
            sim = nxt.get("sim_steps").reshape(-1)
            rew = nxt.get("reward").reshape(-1)
        else:
            sim = nxt.get((e.group, "info", "sim_steps")).reshape(max(e.workers, 1), -1).max(-1).values
            rew = nxt.get((e.group, "reward")).reshape(max(e.workers, 1), -1).mean(-1)
        self._advance(rew.numpy(), nxt.get("done").reshape(-1).numpy(), int(sim.sum().item()))

    def _on_row(self, row: StepRow) -> None:
        self._advance(np.array([row.reward]), np.array([row.done]), int(row.sim_steps))

    def _on_batch(self, data: TensorDictBase) -> None:
        """A whole batch at once (rollout workers): its simulation steps; the last finished episode's return."""
        e = self.envh
        nxt = data.get("next")
        sim = nxt.get("sim_steps") if e.group is None else nxt.get((e.group, "info", "sim_steps")).amax(-2)
        rew = nxt.get("reward") if e.group is None else nxt.get((e.group, "reward")).mean(-2)
        done = nxt.get("done").reshape(*data.batch_size)
        rew = rew.reshape(*data.batch_size).numpy()
        for w in range(data.batch_size[0]):
            for t in range(data.batch_size[1]):
                self._ret[0] += rew[w, t]
                if done[w, t]:
                    self.last_return, self._ret[0] = float(self._ret[0]), 0.0
            self._ret[0] = 0.0
        self.bar.set_postfix(epoch=self.epoch, ep_return=f"{self.last_return:.1f}", refresh=False)
        self.bar.update(int(sim.sum().item()))

    def _advance(self, rewards: np.ndarray, done: np.ndarray, sim_steps: int) -> None:
        """One env step: per-worker rewards and dones, simulation steps over all workers."""
        self._ret += rewards
        for i in np.flatnonzero(done):
            self.last_return = float(self._ret[i])
            self._ret[i] = 0.0
        self.bar.set_postfix(epoch=self.epoch, ep_return=f"{self.last_return:.1f}", refresh=False)
        self.bar.update(sim_steps)

    def new_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self._ret[:] = 0.0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.envh.meter.on_step = None
            self.envh.meter.on_row = None
            self.envh.meter.on_batch = None


def summary_line(row: dict[str, Any], rules: list[str]) -> str:
    """One line per epoch above the progress bar."""
    def f(v, fmt="{:.1f}"):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)

    parts = [f"epoch {row['epoch']}", f"sim {row['sim_steps']}", f"episodes {row['episodes']}",
             f"return {f(row['ep_return'])}"]
    parts += [f"{r} {f(row.get(f'ep_{r}'))}" for r in rules]
    parts += [f"reward/ksim {f(row['reward_per_ksim'])}", f"refused {row['refusals']}"]
    for key, name, fmt in (("kl", "kl", "{:.4f}"), ("loss_td", "td", "{:.3g}"), ("epsilon", "eps", "{:.3f}")):
        if row.get(key) is not None:
            parts.append(f"{name} {f(row[key], fmt)}")
    parts.append(f"{row['time_epoch_s']:.1f} s")
    return "  ".join(parts)
