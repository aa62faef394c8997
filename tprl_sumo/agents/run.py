"""The harness around both trainers: run directory, checkpoints, metrics, seeding, resume, signals, the env.

Run directory (`--out RUN_DIR`)::

    config.toml            the resolved TrainConfig (what --resume starts from)
    metrics.csv            one row per epoch (columns: METRIC_COLUMNS, ep_<rule> per scenario rule)
    tb/                    TensorBoard events (only when the optional `tensorboard` package is installed)
    checkpoints/latest.pt  state after the last finished epoch (epoch 0 = right after initialisation)
    checkpoints/best.pt    the epoch with the highest mean episode return so far
    policy.pt              the final policy (written when the last epoch is done), for `load_policy`

Exactness of `--resume`: every epoch starts with a fresh env reset seeded from (seed, epoch), so the state at an
epoch boundary is fully described by the module/optimiser (and replay buffer) states and the Python, NumPy and
torch RNG states, all in the checkpoint. Checkpoints are written atomically (temp file + `os.replace`) after
each epoch, after the metrics row; a killed run loses at most the epoch in progress.
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import io
import logging
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase, ParallelEnv, Transform, TransformedEnv

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.config import RESUME_MUTABLE, TrainConfig, load_config
from tprl_sumo.errors import UserError

__all__ = [
    "RunDir",
    "train",
    "EnvHandle",
    "build_env",
    "episode_metrics",
    "flat_samples",
    "seed_everything",
    "capture_rng",
    "restore_rng",
    "epoch_seed",
    "atomic_torch_save",
    "deferred_interrupts",
    "workers_ignore_sigint",
    "MetricsLog",
    "METRIC_COLUMNS",
    "TIME_COLUMNS",
    "CHECKPOINT_FORMAT",
]

CHECKPOINT_FORMAT = "tprl-checkpoint"
CHECKPOINT_VERSION = 1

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
    "time_env_s", "time_policy_s", "time_collect_s", "time_update_s", "time_epoch_s", "wall_s",
)
#: columns that depend on the machine's speed (everything else is reproducible from the seed)
TIME_COLUMNS = ("time_env_s", "time_policy_s", "time_collect_s", "time_update_s", "time_epoch_s", "wall_s")


# ---------------------------------------------------------------------------------------------- run dir
@dataclass
class RunDir:
    """Paths of one run directory."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def latest(self) -> Path:
        return self.checkpoints / "latest.pt"

    @property
    def best(self) -> Path:
        return self.checkpoints / "best.pt"

    @property
    def policy(self) -> Path:
        return self.root / "policy.pt"

    @property
    def tb(self) -> Path:
        return self.root / "tb"

    def remove_unstarted(self, keep_root: bool) -> None:
        """Remove what `prepare` created for a new run that never wrote a checkpoint."""
        import shutil

        for p in (self.config, self.metrics):
            p.unlink(missing_ok=True)
        for d in (self.tb, self.checkpoints):
            shutil.rmtree(d, ignore_errors=True)
        if not keep_root:
            with contextlib.suppress(OSError):
                self.root.rmdir()

    # --------------------------------------------------------------------------------------------- setup
    @classmethod
    def prepare(cls, out: str | Path, config: TrainConfig, resume: bool) -> tuple["RunDir", dict | None]:
        """Create a new run dir (refusing an occupied one) or open one for `--resume` (refusing another config).

        Returns the run dir and, on resume, the latest checkpoint."""
        run = cls(Path(out))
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


# ----------------------------------------------------------------------------------------- atomic files
def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a crash leaves either the old or the new file, never a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_torch_save(obj: Any, path: Path) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file raises many types
        raise UserError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path}: not a tprl training checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise UserError(f"{path}: checkpoint version {ckpt.get('version')!r}, this tprl reads {CHECKPOINT_VERSION}")
    return ckpt


# ---------------------------------------------------------------------------------------------- metrics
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
        with open(self.path, newline="") as f:
            text = f.read()
        lines = text.splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):  # a row torn by a kill
            lines = lines[:-1]
        return list(csv.DictReader(lines))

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


# ------------------------------------------------------------------------------------------------ seeds
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def epoch_seed(seed: int, epoch: int) -> int:
    """The env seed of an epoch's reset (independent streams per epoch, reproducible on resume)."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0] % (2**31 - 1))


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
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    torch.set_rng_state(state["torch"])


# ---------------------------------------------------------------------------------------------- signals
def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def termination_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt like Ctrl-C, so both leave the run resumable."""
    if not _main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT/SIGTERM while a metrics row + checkpoint are written; re-raise afterwards."""
    if not _main_thread():
        yield
        return
    got: list[int] = []

    def handler(signum, frame):
        got.append(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if got:
            raise KeyboardInterrupt(f"signal {got[0]}")


@contextlib.contextmanager
def workers_ignore_sigint() -> Iterator[None]:
    """Start env worker processes with SIGINT ignored (inherited across spawn), so Ctrl-C reaches only the
    trainer, which then shuts the workers down in order."""
    if not _main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


# -------------------------------------------------------------------------------------------------- env
class StepMeter(Transform):
    """Pass-through transform in the trainer process: times env steps and resets [s], counts simulation
    steps and feeds the progress bar (`on_step(next_td)`)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.env_s = 0.0
        self._t0 = 0.0
        self.on_step: Callable[[TensorDictBase, TensorDictBase], None] | None = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t0 = time.perf_counter()
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.env_s += time.perf_counter() - self._t0
        if self.on_step is not None:
            self.on_step(tensordict, next_tensordict)
        return next_tensordict

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        self._t0 = time.perf_counter()
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.env_s += time.perf_counter() - self._t0
        return tensordict_reset


class _MultiAgentFactory:
    """Picklable constructor of the multi-agent env for ParallelEnv workers."""

    def __init__(self, scenario: Any, overrides: dict[str, Any]) -> None:
        self.scenario, self.overrides = scenario, overrides

    def __call__(self) -> EnvBase:
        from tprl_sumo.envs.torchrl_env import make_multiagent_env

        return make_multiagent_env(self.scenario, **self.overrides)


@dataclass
class EnvHandle:
    """The training env and what the trainers need to know about it.

    Single agent: keys at the root (`observation`, `action`, `reward`, infos `rule_reward`, `sim_steps`, ...).
    Multi-agent: the PettingZooWrapper group (`("ego", "observation")`, infos under `("ego", "info", ...)`);
    a sample counts only where the agent is alive (`mask`) and active (departed, laps not done).
    """

    env: TransformedEnv
    meter: StepMeter
    group: str | None
    n_agents: int
    workers: int
    obs_size: int
    rule_names: list[str]
    scenario_name: str
    sim_per_env_step: int
    action_spec: Categorical = field(default_factory=lambda: Categorical(n=3, shape=(), dtype=torch.int64))

    def key(self, name: str) -> str | tuple[str, ...]:
        return name if self.group is None else (self.group, name)

    def info_key(self, name: str) -> str | tuple[str, ...]:
        return name if self.group is None else (self.group, "info", name)

    def frames_per_epoch(self, steps_per_epoch: int, multiple: int = 1) -> int:
        """Env steps (collector frames) of an epoch: ceil(sim steps / sim steps per env step), rounded up to a
        multiple of workers x `multiple` rows."""
        frames = math.ceil(steps_per_epoch / self.sim_per_env_step)
        unit = self.workers * multiple
        return max(unit, math.ceil(frames / unit) * unit)

    @property
    def collection_action_spec(self):
        spec = self.env.full_action_spec
        return spec[self.group, "action"] if self.group is not None else spec["action"]

    def close(self) -> None:
        with contextlib.suppress(Exception):  # (`is_closed` is True for a running non-batched env: don't ask)
            self.env.close(raise_if_closed=False)


def check_scenario(cfg: TrainConfig):
    """The scenario of `cfg`, loaded and checked for trainability (UserError otherwise)."""
    path = Path(cfg.env.scenario)
    if not path.is_file():
        raise UserError(f"env.scenario: {path} is not a file")
    sc = scenario_mod.load(path)
    if not sc.egos:
        raise UserError(f"env.scenario: {path} has no ego vehicle to train")
    prefixes = sorted({v.id.rsplit("_", 1)[0] for v in sc.egos})  # how PettingZooWrapper groups agents
    if len(sc.egos) > 1 and len(prefixes) != 1:
        raise UserError(f"env.scenario: the egos of {path} form the groups {prefixes}; the shared-weight "
                        f"trainer needs one group (ids <prefix>_<i>, e.g. ego_0, ego_1)")
    return sc


def build_env(cfg: TrainConfig) -> EnvHandle:
    """The env of a config: one ego -> `make_torchrl_env(workers=W)`; several -> the PettingZooWrapper env
    (in a ParallelEnv for W > 1). Wrapped in a StepMeter."""
    from tprl_sumo.envs.core import EnvConfig, observation_size
    from tprl_sumo.envs.torchrl_env import make_multiagent_env, make_torchrl_env

    e = cfg.env
    path = Path(e.scenario)
    sc = check_scenario(cfg)
    overrides: dict[str, Any] = dict(variant=e.variant, gamma=e.period_gamma, observation=e.observation,
                                     randomize=e.randomize)
    if e.max_episode_time > 0:
        overrides["max_time"] = e.max_episode_time
    n_agents = len(sc.egos)
    rule_names = [r.name for r in sc.rules]
    base: EnvBase | None = None
    try:
        with workers_ignore_sigint():
            if n_agents == 1:
                base = make_torchrl_env(sc, workers=e.workers, **overrides)
                group = None
            else:
                if e.workers > 1:
                    base = ParallelEnv(e.workers, _MultiAgentFactory(sc, overrides))
                else:
                    base = make_multiagent_env(sc, **overrides)
                groups = _groups_of(base)  # (not `group_map`: a ParallelEnv forwards attributes to its workers)
                if len(groups) != 1:
                    raise UserError(f"env.scenario: the egos of {path} form the groups {groups}; the "
                                    f"shared-weight trainer needs one group")
                group = groups[0]
            meter = StepMeter()
            env = TransformedEnv(base, meter)
            if isinstance(base, ParallelEnv) and base.is_closed:
                base.start()  # start the workers now, while SIGINT is ignored
    except BaseException:
        if base is not None:
            with contextlib.suppress(Exception):
                base.close(raise_if_closed=False)
        raise
    variant = e.variant
    return EnvHandle(env=env, meter=meter, group=group, n_agents=n_agents, workers=e.workers,
                     obs_size=observation_size(EnvConfig(observation=e.observation)), rule_names=rule_names,
                     scenario_name=sc.name,
                     sim_per_env_step=sc.decision_period if variant in ("tprl", "tprl-mean") else 1)


def _groups_of(env: EnvBase) -> list[str]:
    """Agent groups of a (batched) multi-agent env: the top-level keys of its action spec."""
    return [k for k in env.full_action_spec.keys() if isinstance(k, str)]


# ------------------------------------------------------------------------------------------- batch data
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


# --------------------------------------------------------------------------------------------- progress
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

    def _on_step(self, td: TensorDictBase, nxt: TensorDictBase) -> None:
        e = self.envh
        if e.group is None:
            sim = nxt.get("sim_steps").reshape(-1)
            rew = nxt.get("reward").reshape(-1)
        else:
            sim = nxt.get((e.group, "info", "sim_steps")).reshape(max(e.workers, 1), -1).max(-1).values
            rew = nxt.get((e.group, "reward")).reshape(max(e.workers, 1), -1).mean(-1)
        done = nxt.get("done").reshape(-1)
        self._ret += rew.numpy()
        for i in np.flatnonzero(done.numpy()):
            self.last_return = float(self._ret[i])
            self._ret[i] = 0.0
        self.bar.set_postfix(epoch=self.epoch, ep_return=f"{self.last_return:.1f}", refresh=False)
        self.bar.update(int(sim.sum().item()))

    def new_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self._ret[:] = 0.0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.envh.meter.on_step = None


# ------------------------------------------------------------------------------------------- the entry
def train(config: TrainConfig, out: str | Path, resume: bool = False) -> dict[str, Any]:
    """Train a policy as `config` says into run directory `out` (see the module docstring for its layout).

    Returns a summary: run dir, epochs done, last metrics row, best return, policy path. Ctrl-C / SIGTERM raise
    KeyboardInterrupt after closing the envs; checkpoints/latest.pt (the last finished epoch) resumes the run."""
    config.validate()
    check_scenario(config)  # before the run dir is created: a bad scenario leaves nothing behind
    existed = Path(out).exists()
    run, ckpt = RunDir.prepare(out, config, resume)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its per-buffer INFO lines would drown the bar
    try:
        with termination_as_interrupt():
            if config.run.algo == "ppo":
                from tprl_sumo.agents.ppo import train_ppo

                return train_ppo(config, run, ckpt)
            from tprl_sumo.agents.ddqn import train_ddqn

            return train_ddqn(config, run, ckpt)
    except BaseException:
        if ckpt is None and not run.latest.exists():
            run.remove_unstarted(existed)  # failed before the first checkpoint: leave no half-made run behind
        raise


@dataclass
class Counters:
    """Cumulative counters kept in checkpoints."""

    epoch: int = 0
    sim_steps: int = 0
    env_steps: int = 0
    episodes: int = 0
    grad_steps: int = 0
    best_return: float = float("-inf")
    wall_s: float = 0.0

    def state(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_state(cls, d: dict[str, Any]) -> "Counters":
        return cls(**d)


def checkpoint(*, counters: Counters, config: TrainConfig, modules: dict[str, Any], policy: dict[str, Any],
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint dict (weights_only-loadable)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "epoch": counters.epoch,
        "counters": counters.state(),
        "config": config.to_dict(),
        "modules": modules,
        "rng": capture_rng(),
        "policy": policy,
        **(extra or {}),
    }


def finish_epoch(run: RunDir, log: MetricsLog, row: dict[str, Any], ckpt: dict[str, Any],
                 improved: bool) -> None:
    """Metrics row first, then latest.pt (and best.pt), all with interrupts held: a kill leaves a consistent
    pair (on resume, rows beyond the checkpoint's epoch are dropped)."""
    with deferred_interrupts():
        log.append(row)
        atomic_torch_save(ckpt, run.latest)
        if improved or not run.best.exists():
            atomic_torch_save(ckpt, run.best)


def close_epoch(run: RunDir, log: MetricsLog, counters: Counters, envh: EnvHandle, policy_time: "PolicyTimer",
                epoch: int, stats: dict[str, Any], env_steps: int, t_start: float, t_collect: float,
                t_update: float, algo_columns: dict[str, Any], state: Callable[[], dict[str, Any]],
                recorder: "EpisodeRecorder", progress: "Progress") -> dict[str, Any]:
    """End an epoch the same way for every trainer: advance the counters, write the metrics row (common columns,
    `algo_columns`, timings [s] since `t_start`) and the checkpoints (`state()` is called after the counters
    moved; best.pt when the mean episode return improved), record an episode when due, print the summary line."""
    counters.epoch = epoch
    counters.sim_steps += stats["epoch_sim_steps"]
    counters.env_steps += env_steps
    counters.episodes += stats["episodes"]
    t_epoch = time.perf_counter() - t_start
    counters.wall_s += t_epoch
    row = {"epoch": epoch, "sim_steps": counters.sim_steps, "env_steps": counters.env_steps,
           "episodes_total": counters.episodes, **{k: v for k, v in stats.items() if k != "epoch_sim_steps"},
           **algo_columns, "grad_steps": counters.grad_steps,
           "time_env_s": envh.meter.env_s, "time_policy_s": policy_time.s, "time_collect_s": t_collect,
           "time_update_s": t_update, "time_epoch_s": t_epoch, "wall_s": counters.wall_s}
    finish_epoch(run, log, row, state(), is_improvement(counters, stats["ep_return"]))
    recorder(epoch)
    if progress.bar is not None:
        progress.bar.write(summary_line(row, envh.rule_names))
    return row


def finish_training(run: RunDir, log: MetricsLog, counters: Counters, record: dict[str, Any]) -> dict[str, Any]:
    """Write the final policy (`record`, for `load_policy`) and return the trainer's summary."""
    atomic_torch_save(record, run.policy)
    return {"run_dir": str(run.root), "epochs": counters.epoch, "sim_steps": counters.sim_steps,
            "best_return": counters.best_return, "policy": str(run.policy),
            "last": log.read()[-1] if counters.epoch else {}}


class EpisodeRecorder:
    """Records a greedy episode of the latest policy every `run.record_every` epochs, in a child process.

    The child runs `tprl evaluate RUN_DIR/checkpoints/latest.pt` on the training scenario (one SUMO per process:
    the training env keeps this process's libsumo) into RUN_DIR/episodes/epoch_<k>/ (recording/, trace.csv,
    events.json, plans.json, metrics.json); training goes on meanwhile. `close()` waits for it.
    """

    def __init__(self, cfg: TrainConfig, run: RunDir) -> None:
        self.every = cfg.run.record_every
        self.cfg, self.run = cfg, run
        self.proc: subprocess.Popen | None = None

    def __call__(self, epoch: int) -> None:
        if self.every <= 0 or epoch % self.every:
            return
        self.close()
        out = self.run.root / "episodes" / f"epoch_{epoch}"
        if out.exists():
            shutil.rmtree(out)  # a recording cut short by an interruption is redone
        out.parent.mkdir(parents=True, exist_ok=True)
        snapshot = out.parent / f".epoch_{epoch}.pt"
        shutil.copyfile(self.run.latest, snapshot)  # latest.pt moves on while the child runs
        cmd = [sys.executable, "-m", "tprl_sumo.cli", "evaluate", str(snapshot), "--scenario",
               str(self.cfg.env.scenario), "--laps", str(_scenario_laps(self.cfg.env.scenario)),
               "--seed", str(epoch_seed(self.cfg.run.seed, epoch)), "--out", str(out), "--json"]
        log = (out.parent / f"epoch_{epoch}.log").open("w")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        self._snapshot, self._log = snapshot, log

    def close(self) -> None:
        if self.proc is not None:
            self.proc.wait()
            self._log.close()
            self._snapshot.unlink(missing_ok=True)
            self.proc = None


def _scenario_laps(path: str) -> int:
    from tprl_sumo import scenario as scenario_mod

    return scenario_mod.load(path).episode.ego_laps or 1


def is_improvement(counters: Counters, ep_return: float) -> bool:
    """best.pt = the epoch with the highest mean episode return (epochs that finished no episode don't count)."""
    if math.isnan(ep_return) or ep_return <= counters.best_return:
        return False
    counters.best_return = ep_return
    return True


class PolicyTimer:
    """Wall time spent in the acting policy's forward [s] (forward hooks on the actor module)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.s = 0.0
        self._t0 = 0.0
        module.register_forward_pre_hook(self._pre)
        module.register_forward_hook(self._post)

    def _pre(self, *args) -> None:
        self._t0 = time.perf_counter()

    def _post(self, *args) -> None:
        self.s += time.perf_counter() - self._t0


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
