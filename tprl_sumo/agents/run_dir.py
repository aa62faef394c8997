"""Opening a training run directory (`layout.RunDir`): a new run refuses an occupied directory, `--resume`
refuses another config; a run that fails before its first checkpoint leaves nothing behind."""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path
from typing import Any

from tprl_sumo.agents.checkpoint import load_checkpoint
from tprl_sumo.agents.config import RESUME_MUTABLE, TrainConfig, load_config
from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.errors import UserError
from tprl_sumo.layout import RunDir

__all__ = ["open_run_dir", "remove_unstarted"]


def open_run_dir(out: str | Path, config: TrainConfig, resume: bool) -> tuple[RunDir, dict[str, Any] | None]:
    """Create a new run dir (refusing an occupied one) or open one for `--resume` (refusing another config).

    Returns the run dir and, on resume, its latest checkpoint."""
    run = RunDir(Path(out))
    root = run.root
    if not resume:
        if root.exists() and not root.is_dir():
            raise UserError(f"--out {root}: exists and is not a directory")
        if root.is_dir() and any(root.iterdir()):
            what = "holds a training run" if run.config.exists() or run.checkpoints.exists() else "is not empty"
            raise UserError(f"--out {root}: {what}; pass --resume to continue it, or choose a new directory")
        run.checkpoints.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run.config, config.to_toml())
        return run, None
    if not run.config.is_file():
        raise UserError(f"--resume: {root} holds no config.toml (not a `tprl train` run directory)")
    if not run.latest.is_file():
        raise UserError(f"--resume: {run.latest} is missing; nothing to resume")
    saved = load_config(run.config)
    diff = {k: v for k, v in saved.diff(config).items() if k not in RESUME_MUTABLE}
    if diff:
        lines = ", ".join(f"{k}: run has {a!r}, asked {b!r}" for k, (a, b) in sorted(diff.items()))
        raise UserError(f"--resume: {root} was trained with another config ({lines}); only "
                        f"{', '.join(sorted(RESUME_MUTABLE))} may change on resume")
    ckpt = load_checkpoint(run.latest)
    ck_cfg = TrainConfig.from_dict(ckpt["config"], source=str(run.latest))
    bad = {k for k in ck_cfg.diff(config) if k not in RESUME_MUTABLE}
    if bad:
        raise UserError(f"--resume: {run.latest} does not belong to {run.config} (differs in {sorted(bad)})")
    if ckpt["epoch"] > config.run.epochs:
        raise UserError(f"--resume: the run is at epoch {ckpt['epoch']}, beyond run.epochs = "
                        f"{config.run.epochs}; raise --epochs to train longer")
    if saved.diff(config):
        atomic_write_text(run.config, config.to_toml())
    return run, ckpt


def remove_unstarted(run: RunDir, keep_root: bool) -> None:
    """Remove what `open_run_dir` created for a new run that never wrote a checkpoint."""
    for p in (run.config, run.metrics):
        p.unlink(missing_ok=True)
    for d in (run.tb, run.checkpoints):
        shutil.rmtree(d, ignore_errors=True)
    if not keep_root:
        with contextlib.suppress(OSError):
            run.root.rmdir()
