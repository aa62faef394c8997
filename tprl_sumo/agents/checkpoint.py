"""The checkpoint format of a training run: what `checkpoints/latest.pt` and `best.pt` hold, written atomically.

A checkpoint is a plain dict loadable with `torch.load(weights_only=True)`: `format`, `version`, `epoch`,
`counters`, `config` (the resolved TrainConfig), `modules` (state_dicts of the trainer's nets, optimiser and,
for DDQN, the replay buffer), `rng` (Python, NumPy and torch RNG states) and `policy` (the policy record of
`agents.policy`). Exactness of `--resume`: every epoch starts with a fresh env reset seeded from (seed, epoch),
so the state at an epoch boundary is fully described by the modules and the RNG states.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from tprl_sumo.agents.seeding import capture_rng
from tprl_sumo.atomic import atomic_write_bytes
from tprl_sumo.errors import UserError

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "make_checkpoint", "load_checkpoint", "atomic_torch_save"]

CHECKPOINT_FORMAT = "tprl-checkpoint"
CHECKPOINT_VERSION = 1


def make_checkpoint(*, epoch: int, counters: dict[str, Any], config: dict[str, Any], modules: dict[str, Any],
                    policy: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint dict of the current state (the RNG states are captured now)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "epoch": epoch,
        "counters": counters,
        "config": config,
        "modules": modules,
        "rng": capture_rng(),
        "policy": policy,
    }


def atomic_torch_save(obj: Any, path: Path) -> None:
    """`torch.save` through `atomic_write_bytes`: a kill never leaves a torn checkpoint."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint dict, checked for format and version (UserError naming the file otherwise)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file raises many types
        raise UserError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path}: not a tprl training checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise UserError(f"{path}: checkpoint version {ckpt.get('version')!r}, this tprl reads {CHECKPOINT_VERSION}")
    return ckpt
