"""One seed for Python, NumPy and torch; per-epoch env seeds; RNG states as checkpoint values."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

__all__ = ["worker_seed", "seed_everything", "epoch_seed", "capture_rng", "restore_rng"]


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def epoch_seed(seed: int, epoch: int) -> int:
    """The env seed of an epoch's reset (independent streams per epoch, reproducible on resume)."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0] % (2**31 - 1))


def worker_seed(epoch_seed: int, worker: int, batch: int, stream: str) -> int:
    """Rollout worker `worker`'s seed for `stream` ('env': its reset, 'act': its acting RNG) in batch `batch` of
    the epoch whose seed is `epoch_seed`: from these numbers only, so any process on any node draws the same."""
    code = {"env": 0, "act": 1}[stream]
    return int(np.random.SeedSequence([epoch_seed, worker, batch, code]).generate_state(1)[0] % (2**31 - 1))


def capture_rng() -> dict[str, Any]:
    """Python, NumPy and torch RNG states as weights_only-loadable values."""
    np_state = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "torch": torch.get_rng_state(),
    }


def restore_rng(state: dict[str, Any]) -> None:
    """Set the generators to a `capture_rng` state."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    torch.set_rng_state(state["torch"])
