"""metrics.csv of a training run (one row per epoch, each written and fsynced at once) and TensorBoard scalars."""

from __future__ import annotations

import csv
import importlib.util
import io
import math
import os
from typing import Any

from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.layout import RunDir, read_csv_rows

__all__ = ["MetricsLog", "METRIC_COLUMNS", "TIME_COLUMNS", "PLACEMENT_COLUMNS"]

#: metrics.csv columns; `ep_<rule>` columns (one per scenario rule) follow `ep_len_sim`
METRIC_COLUMNS = (
    "epoch",          # 1-based epoch index
    "sim_steps",      # cumulative simulation steps (env steps x sim steps per env step)
    "env_steps",      # cumulative env steps (one per worker per collector step)
    "samples",        # learning samples of this epoch (multi-agent: active agent-steps only)
    "episodes",       # episodes finished in this epoch (an epoch starts with a fresh reset; a cut one is lost)
    "episodes_total",
    "ep_return",      # mean return of the finished episodes (per agent), unscaled
    "ep_len_sim",     # mean length of the finished episodes [sim steps]
    # ep_<rule>: mean per-episode reward of each rule (e.g. ep_R1, ep_R2)
    "reward_per_ksim",  # the learner's reward of the epoch per 1000 sim steps (defined even when no episode finished)
    "step_reward_per_ksim",  # the env's per-step reward (rules + progress, undiscounted) per 1000 sim steps: the
    #                          one reward curve comparable across variants (tprl discounts, tprl-mean averages)
    # ksim_<rule>: each rule's per-step reward per 1000 sim steps (e.g. ksim_R1), comparable across variants
    "refusals",       # refused lane-change commands in this epoch
    "emergency_brakes",  # emergency-brake activations in this epoch
    "loss_policy", "loss_value", "entropy", "kl", "clip_fraction", "policy_steps",  # PPO
    "loss_td", "q_mean", "epsilon",  # DDQN
    "grad_steps",     # cumulative gradient steps
    "collector_nodes",  # where the epoch's samples came from: distinct Ray node ids (';'-joined) or 'local'
    "time_env_s", "time_policy_s", "time_collect_s", "time_update_s", "time_epoch_s", "wall_s",
)
#: columns that depend on the machine's speed (everything else is reproducible from the seed)
TIME_COLUMNS = ("time_env_s", "time_policy_s", "time_collect_s", "time_update_s", "time_epoch_s", "wall_s")
#: columns that say where the run ran (equal metrics otherwise, local or on Ray, on one node or several)
PLACEMENT_COLUMNS = ("collector_nodes",)


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class MetricsLog:
    """metrics.csv (each row written and fsynced at once) and, if installed, TensorBoard scalars."""

    def __init__(self, run: RunDir, rule_names: list[str], tensorboard: bool) -> None:
        cols = list(METRIC_COLUMNS)
        i = cols.index("ep_len_sim") + 1
        j = cols.index("step_reward_per_ksim") + 1
        self.columns = (cols[:i] + [f"ep_{r}" for r in rule_names] + cols[i:j] + [f"ksim_{r}" for r in rule_names]
                        + cols[j:])
        self.path = run.metrics
        self._tb = None
        if tensorboard and importlib.util.find_spec("tensorboard") is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(log_dir=str(run.tb))

    def truncate(self, last_epoch: int) -> None:
        """Keep the header and the complete rows of epochs <= last_epoch (on resume after a kill)."""
        rows = self.read() if self.path.exists() else []
        keep = [r for r in rows if int(r["epoch"]) <= last_epoch]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.columns, lineterminator="\n")
        w.writeheader()
        for r in keep:
            w.writerow({k: r.get(k, "") for k in self.columns})
        atomic_write_text(self.path, buf.getvalue())

    def read(self) -> list[dict[str, str]]:
        """The complete rows (a row torn by a kill is dropped)."""
        return read_csv_rows(self.path)

    def append(self, row: dict[str, Any]) -> None:
        unknown = set(row) - set(self.columns)
        assert not unknown, f"metrics row has unknown columns {unknown}"
        new = not self.path.exists() or self.path.stat().st_size == 0
        line = io.StringIO()
        w = csv.DictWriter(line, fieldnames=self.columns, lineterminator="\n")
        if new:
            w.writeheader()
        w.writerow({k: _fmt(row.get(k)) for k in self.columns})
        with open(self.path, "a") as f:
            f.write(line.getvalue())
            f.flush()
            os.fsync(f.fileno())
        if self._tb is not None:
            step = int(row["sim_steps"])
            for k, v in row.items():
                if k in ("epoch", "sim_steps") or v is None or (isinstance(v, float) and math.isnan(v)):
                    continue
                group = ("losses" if k.startswith(("loss_", "kl", "entropy", "clip", "q_"))
                         else "time" if k.startswith(("time_", "wall")) else "charts")
                self._tb.add_scalar(f"{group}/{k}", float(v), step)
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
