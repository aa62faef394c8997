"""What the trainers read from a collected batch: per-agent arrays, the valid learning samples, and the
episode statistics of an epoch's metrics row (the same for single- and multi-agent envs)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from tprl_sumo.agents.env_handle import EnvHandle

__all__ = ["episode_metrics", "flat_samples", "valid_mask"]


def _per_agent(data: TensorDictBase, envh: EnvHandle) -> dict[str, np.ndarray]:
    """Arrays [W, T, A(, R)] of a collected batch (W = 1 without workers, A = 1 for a single agent)."""
    if data.ndim == 1:
        data = data.unsqueeze(0)
    nxt = data["next"]

    def arr(td: TensorDictBase, key) -> np.ndarray:
        return td.get(key).detach().cpu().numpy().astype(np.float64)

    if envh.group is None:
        out = {
            "reward": arr(nxt, "reward")[..., 0][..., None],
            "rules": arr(nxt, "rule_reward")[:, :, None, :],
            "progress": arr(nxt, "progress")[..., 0][..., None],
            "sim": arr(nxt, "sim_steps")[..., 0][..., None],
            "refused": arr(nxt, "refused")[..., 0][..., None],
            "brakes": arr(nxt, "emergency_brakes")[..., 0][..., None],
        }
        out["valid"] = np.ones_like(out["reward"], dtype=bool)
    else:
        g = envh.group
        out = {
            "reward": arr(nxt, (g, "reward"))[..., 0],
            "rules": arr(nxt, (g, "info", "rule_reward")),
            "progress": arr(nxt, (g, "info", "progress")),
            "sim": arr(nxt, (g, "info", "sim_steps")),
            "refused": arr(nxt, (g, "info", "refused")),
            "brakes": arr(nxt, (g, "info", "emergency_brakes")),
        }
        out["valid"] = valid_mask(data, envh).cpu().numpy()
    out["done"] = data.get(("next", "done")).cpu().numpy()[..., 0].astype(bool)
    if not envh.rule_names:
        out["rules"] = out["rules"][..., :0]
    return out


def valid_mask(data: TensorDictBase, envh: EnvHandle) -> torch.Tensor:
    """Which agent-steps are learning samples: alive (wrapper mask) and active at the time of the action."""
    if envh.group is None:
        return torch.ones(data.batch_size, dtype=torch.bool)
    g = envh.group
    return data.get((g, "mask")).bool() & (data.get((g, "info", "active")) > 0.5)


def episode_metrics(data: TensorDictBase, envh: EnvHandle) -> dict[str, Any]:
    """Episode statistics of one epoch's batch (episodes are per env; returns averaged over agents)."""
    a = _per_agent(data, envh)
    valid = a["valid"]
    reward = np.where(valid, a["reward"], 0.0)
    rules = np.where(valid[..., None], a["rules"], 0.0)
    sim = np.where(valid, a["sim"], 0.0)
    W, T, A = reward.shape
    env_sim = sim.max(axis=2)  # [W, T] simulation steps of each env step
    returns, lengths, rule_sums = [], [], []
    for w in range(W):
        start = 0
        for t in np.flatnonzero(a["done"][w]):
            seg = slice(start, t + 1)
            alive = valid[w, seg].any(axis=0)  # agents that took part in this episode
            if alive.any():
                returns.append(reward[w, seg].sum(axis=0)[alive].mean())
                rule_sums.append(rules[w, seg].sum(axis=0)[alive].mean(axis=0))
            lengths.append(env_sim[w, seg].sum())
            start = t + 1
    total_sim = float(env_sim.sum())
    out: dict[str, Any] = {
        "epoch_sim_steps": int(total_sim),
        "samples": int(valid.sum()),
        "episodes": len(lengths),
        "ep_return": float(np.mean(returns)) if returns else float("nan"),
        "ep_len_sim": float(np.mean(lengths)) if lengths else float("nan"),
        "reward_per_ksim": float(reward.sum() / A / total_sim * 1000.0) if total_sim else float("nan"),
        "refusals": int(np.where(valid, a["refused"], 0).sum()),
        "emergency_brakes": int(np.where(valid, a["brakes"], 0).sum()),
    }
    progress = np.where(valid, a["progress"], 0.0)
    per_ksim = 1000.0 / A / total_sim if total_sim else float("nan")
    out["step_reward_per_ksim"] = float((rules.sum() + progress.sum()) * per_ksim)
    per_rule = np.mean(rule_sums, axis=0) if rule_sums else np.full(len(envh.rule_names), np.nan)
    for i, r in enumerate(envh.rule_names):
        out[f"ep_{r}"] = float(per_rule[i])
        out[f"ksim_{r}"] = float(rules[..., i].sum() * per_ksim)
    return out


def flat_samples(data: TensorDictBase, envh: EnvHandle, keys: list[str],
                 next_keys: tuple[str, ...] = ()) -> TensorDictBase:
    """The learning samples of a batch as one flat TensorDict with root keys (`observation`, `action`, ...,
    and `("next", k)` for `next_keys`); multi-agent: the agent dim is flattened and inactive agent-steps dropped."""
    if envh.group is None:
        src, nxt = data, data["next"]
    else:
        src, nxt = data[envh.group], data["next", envh.group]
    out = TensorDict({k: src.get(k) for k in keys}, batch_size=src.batch_size)
    if next_keys:
        nd = TensorDict({k: nxt.get(k) for k in next_keys}, batch_size=src.batch_size)
        if envh.group is not None:  # root done flags expanded to the agents where the group lacks them
            for k in next_keys:
                if k not in nd.keys():
                    nd.set(k, data["next"].get(k).unsqueeze(-2).expand(*src.batch_size, 1))
        out.set("next", nd)
    out = out.reshape(-1)
    mask = valid_mask(data, envh).reshape(-1)
    return out[mask] if envh.group is not None else out
