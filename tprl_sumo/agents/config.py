"""Training configuration: one `TrainConfig` of four sections (run, env, ppo, ddqn), loadable from TOML.

Precedence: dataclass defaults < `--config FILE` < command-line flags and `--set section.key=value`. The resolved
config is written to `RUN_DIR/config.toml`; `--resume` starts from that file. Every field's docstring (the string
literal under it) is its help text; `config_reference()` renders them for docs/training.md.

Bad input raises `UserError` naming the key (`ppo.clip`), the expected value and what was given.
"""

from __future__ import annotations

import ast
import inspect
import math
import sys
import textwrap
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from functools import cache
from pathlib import Path
from typing import Any, get_type_hints

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

import tomli_w

from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.errors import UserError
from tprl_sumo.scenario import TRAIN_SCENARIO

__all__ = [
    "ALGOS",
    "VARIANTS",
    "RunSection",
    "EnvSection",
    "PPOSection",
    "DDQNSection",
    "TrainConfig",
    "load_config",
    "resolve_config",
    "builtin_configs",
    "read_toml_file",
    "config_reference",
    "field_docs",
    "RESUME_MUTABLE",
]

ALGOS = ("ppo", "ddqn")
OBSERVATIONS = ("paper", "extended")
COLLECTORS = ("direct", "torchrl")
ACTIVATIONS = ("tanh", "relu", "elu")
TARGET_UPDATES = ("soft", "hard")
DQN_LOSSES = ("l2", "smooth_l1")

#: keys that may differ between a run and its `--resume` (they do not change what is computed)
RESUME_MUTABLE = frozenset({"run.epochs", "run.progress", "run.tensorboard", "run.ray", "run.collector"})


def _bad(key: str, expected: str, got: Any) -> UserError:
    return UserError(f"{key}: expected {expected} (got {got!r})")


@dataclass(frozen=True)
class RunSection:
    """What to train and for how long."""

    algo: str = "ppo"
    """learning algorithm: ppo | ddqn"""
    seed: int = 0
    """one seed for Python `random`, NumPy, torch and the env resets (hence SUMO)"""
    epochs: int = 50
    """number of epochs; may be raised on --resume to train longer"""
    steps_per_epoch: int = 20000
    """SIMULATION steps per epoch [sim steps]; env steps = ceil(this / sim steps per env step) (N for tprl)"""
    reward_scale: float = 1.0
    """factor on the reward the learner sees (metrics stay unscaled); 1 = the paper"""
    torch_threads: int = 1
    """torch intra-op threads in the trainer process (the nets are tiny; 1 is fastest and reproducible)"""
    collector: str = "direct"
    """rollout collector for one ego in one process: direct (plain arrays per step, the batch built once) |
    torchrl (TorchRL's Collector); both give the same batch, direct in less time; several workers or egos
    always use TorchRL's"""
    collectors: int = 0
    """rollout workers (processes, each with its own SUMO and a seed stream from (seed, epoch, worker)); the
    epoch's steps are split evenly between them; 0 = collect in the trainer's process (or env.workers)"""
    ray: str = ""
    """run the rollout workers as Ray actors: auto (the running cluster) | local (start one here) | HOST:PORT;
    empty = local processes"""
    progress: bool = True
    """show a tqdm progress bar over simulation steps"""
    tensorboard: bool = True
    """also write TensorBoard events to RUN_DIR/tb when the optional `tensorboard` package is installed"""
    record_every: int = 0
    """record one greedy episode of the training scenario every K epochs into RUN_DIR/episodes/epoch_<K>/
    (for `tprl replay export RUN_DIR --episode K`); 0 = never"""

    def validate(self) -> None:
        _choice("run.algo", self.algo, ALGOS)
        _int_range("run.record_every", self.record_every, 0)
        _int_range("run.seed", self.seed, 0, 2**31 - 1)
        _int_range("run.epochs", self.epochs, 1)
        _int_range("run.steps_per_epoch", self.steps_per_epoch, 1)
        _positive("run.reward_scale", self.reward_scale)
        _int_range("run.torch_threads", self.torch_threads, 1)
        _choice("run.collector", self.collector, COLLECTORS)
        _int_range("run.collectors", self.collectors, 0, 256)
        if self.ray and not self.collectors:
            raise _bad("run.ray", "to be used with run.collectors >= 1", self.ray)


@dataclass(frozen=True)
class EnvSection:
    """The environment: scenario, time-period variant and how many SUMO processes."""

    scenario: str = TRAIN_SCENARIO
    """scenario TOML or built-in name; one ego = single-agent PPO/DDQN, several egos = independent learners
    with shared weights"""
    variant: str = "tprl"
    """time-period variant: no-skip | period-skip | tprl | tprl-mean (see docs/training.md, sample accounting)"""
    period_gamma: float = 0.99
    """discount INSIDE one decision period (tprl: r = sum_n gamma^n r_n); the learner's gamma is separate"""
    observation: str = "paper"
    """observation: paper = {r_s, r_d, d_l, d_r, v}; extended = + the k nearest vehicles"""
    randomize: bool = False
    """draw each episode from the scenario's [randomize] table (depart times, speeds, lanes, number of targets;
    seeded from the episode's reset seed, so runs repeat); the scenario must have the table"""
    max_episode_time: float = 0.0
    """[s] end episodes earlier than the scenario's max_time (0 = the scenario's); for short tests"""
    workers: int = 1
    """env worker processes (TorchRL ParallelEnv, one SUMO each); the policy runs batched in the trainer"""

    def validate(self) -> None:
        if not isinstance(self.scenario, str) or not self.scenario:
            raise _bad("env.scenario", "a scenario file path", self.scenario)
        _choice("env.variant", self.variant, VARIANTS)
        if not 0.0 < self.period_gamma <= 1.0:
            raise _bad("env.period_gamma", "a number in (0, 1]", self.period_gamma)
        _choice("env.observation", self.observation, OBSERVATIONS)
        if not self.max_episode_time >= 0.0 or not math.isfinite(self.max_episode_time):
            raise _bad("env.max_episode_time", "a number >= 0 [s] (0 = the scenario's max_time)",
                       self.max_episode_time)
        _int_range("env.workers", self.workers, 1, 64)


@dataclass(frozen=True)
class PPOSection:
    """PPO (clipped objective, GAE); defaults = the paper's table (Spinning Up PPO)."""

    policy_lr: float = 1e-3
    """Adam learning rate of the policy net"""
    value_lr: float = 3e-4
    """Adam learning rate of the value net"""
    train_iters: int = 80
    """gradient steps per epoch (for policy and value alike)"""
    minibatch: int = 46
    """samples per gradient step, drawn without replacement from the epoch's batch (cycling)"""
    clip: float = 0.2
    """PPO ratio clip epsilon"""
    gamma: float = 0.99
    """discount between consecutive SAMPLES (one decision; for tprl the in-period discount is env.period_gamma)"""
    gae_lambda: float = 0.97
    """GAE lambda"""
    target_kl: float = 0.01
    """stop the epoch's policy steps once the full-batch approx KL exceeds 1.5 x this (Spinning Up); 0 = off"""
    entropy_coeff: float = 0.0
    """entropy bonus coefficient (Spinning Up: none)"""
    normalize_advantage: bool = True
    """normalise advantages over the epoch's batch (Spinning Up)"""
    max_grad_norm: float = 0.0
    """clip the gradient norm of each net (0 = off, as Spinning Up)"""
    hidden: list[int] = field(default_factory=lambda: [64, 32])
    """hidden layer sizes of the policy MLP"""
    value_hidden: list[int] = field(default_factory=lambda: [64, 32])
    """hidden layer sizes of the value MLP"""
    activation: str = "tanh"
    """activation of both MLPs: tanh | relu | elu"""

    def validate(self) -> None:
        _positive("ppo.policy_lr", self.policy_lr)
        _positive("ppo.value_lr", self.value_lr)
        _int_range("ppo.train_iters", self.train_iters, 1)
        _int_range("ppo.minibatch", self.minibatch, 1)
        if not 0.0 < self.clip < 1.0:
            raise _bad("ppo.clip", "a number in (0, 1)", self.clip)
        _unit("ppo.gamma", self.gamma)
        _unit("ppo.gae_lambda", self.gae_lambda)
        _nonneg("ppo.target_kl", self.target_kl)
        _nonneg("ppo.entropy_coeff", self.entropy_coeff)
        _nonneg("ppo.max_grad_norm", self.max_grad_norm)
        _layers("ppo.hidden", self.hidden)
        _layers("ppo.value_hidden", self.value_hidden)
        _choice("ppo.activation", self.activation, ACTIVATIONS)


@dataclass(frozen=True)
class DDQNSection:
    """Double DQN (delayed target network, epsilon-greedy, replay buffer); the paper gives no table."""

    lr: float = 1e-3
    """Adam learning rate of the Q net"""
    gamma: float = 0.99
    """discount between consecutive samples (as ppo.gamma)"""
    batch_size: int = 64
    """samples per gradient step, drawn uniformly from the replay buffer"""
    buffer_size: int = 100_000
    """replay buffer capacity [samples]"""
    learning_starts: int = 128
    """no gradient step before the buffer holds this many samples"""
    updates_per_sample: float = 1.0
    """gradient steps per new sample (update-to-data ratio), done after each collection chunk"""
    max_updates_per_chunk: int = 250
    """cap on the gradient steps after one chunk (0 = no cap): per-step variants store a sample every sim step,
    so without it their update cost grows 300-fold over tprl's (6.4 ms per step; 20k steps = 128 s per epoch)"""
    collect_sim_steps: int = 2000
    """[sim steps] about this much collection between update phases (an epoch is cut into equal chunks)"""
    eps_init: float = 1.0
    """initial epsilon of epsilon-greedy"""
    eps_end: float = 0.05
    """final epsilon"""
    eps_anneal_sim_steps: int = 100_000
    """[sim steps] linear annealing of epsilon from eps_init to eps_end (stepped after each chunk)"""
    target_update: str = "soft"
    """target network update: soft (Polyak, tau per gradient step) | hard (copy every hard_update_period)"""
    tau: float = 0.005
    """soft update rate per gradient step"""
    hard_update_period: int = 250
    """gradient steps between hard target copies"""
    loss: str = "smooth_l1"
    """TD loss: smooth_l1 (Huber) | l2"""
    max_grad_norm: float = 10.0
    """clip the Q net gradient norm (0 = off)"""
    hidden: list[int] = field(default_factory=lambda: [64, 32])
    """hidden layer sizes of the Q MLP"""
    activation: str = "tanh"
    """activation of the Q MLP: tanh | relu | elu"""

    def validate(self) -> None:
        _positive("ddqn.lr", self.lr)
        _unit("ddqn.gamma", self.gamma)
        _int_range("ddqn.batch_size", self.batch_size, 1)
        _int_range("ddqn.buffer_size", self.buffer_size, 1)
        _int_range("ddqn.learning_starts", self.learning_starts, 0)
        _nonneg("ddqn.updates_per_sample", self.updates_per_sample)
        _int_range("ddqn.max_updates_per_chunk", self.max_updates_per_chunk, 0)
        _int_range("ddqn.collect_sim_steps", self.collect_sim_steps, 1)
        _unit("ddqn.eps_init", self.eps_init, closed=True)
        _unit("ddqn.eps_end", self.eps_end, closed=True)
        _int_range("ddqn.eps_anneal_sim_steps", self.eps_anneal_sim_steps, 1)
        _choice("ddqn.target_update", self.target_update, TARGET_UPDATES)
        _unit("ddqn.tau", self.tau)
        _int_range("ddqn.hard_update_period", self.hard_update_period, 1)
        _choice("ddqn.loss", self.loss, DQN_LOSSES)
        _nonneg("ddqn.max_grad_norm", self.max_grad_norm)
        _layers("ddqn.hidden", self.hidden)
        _choice("ddqn.activation", self.activation, ACTIVATIONS)


SECTIONS: dict[str, type] = {"run": RunSection, "env": EnvSection, "ppo": PPOSection, "ddqn": DDQNSection}


@dataclass(frozen=True)
class TrainConfig:
    """All hyperparameters of one training run, grouped by component."""

    run: RunSection = field(default_factory=RunSection)
    env: EnvSection = field(default_factory=EnvSection)
    ppo: PPOSection = field(default_factory=PPOSection)
    ddqn: DDQNSection = field(default_factory=DDQNSection)

    def validate(self) -> TrainConfig:
        for name in SECTIONS:
            getattr(self, name).validate()
        if self.run.collectors and self.env.workers > 1:
            raise _bad("env.workers", "1 with run.collectors (the rollout workers are the processes)",
                       self.env.workers)
        return self

    # ----------------------------------------------------------------------------------------- conversion
    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: asdict(getattr(self, name)) for name in SECTIONS}

    def to_toml(self) -> str:
        head = "# Resolved training config (tprl train); `tprl train --out DIR --resume` continues from it.\n"
        return head + tomli_w.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        """A config from nested `{section: {key: value}}`; unknown sections/keys and wrong types are errors."""
        return cls().merged(data, source)

    def merged(self, data: dict[str, Any], source: str = "config") -> TrainConfig:
        """This config with the values of `data` (nested dict) replaced, type-checked and validated."""
        if not isinstance(data, dict):
            raise UserError(f"{source}: expected a table of sections {sorted(SECTIONS)}")
        sections = {name: getattr(self, name) for name in SECTIONS}
        for name, values in data.items():
            if name not in SECTIONS:
                raise UserError(f"{source}: unknown section [{name}]; expected one of "
                                f"{', '.join(f'[{s}]' for s in SECTIONS)}")
            if not isinstance(values, dict):
                raise UserError(f"{source}: [{name}] must be a table of keys (got {values!r})")
            sec_cls = SECTIONS[name]
            hints = _hints(sec_cls)
            changes = {}
            for key, value in values.items():
                if key not in hints:
                    raise UserError(f"{source}: unknown key {name}.{key}; [{name}] has "
                                    f"{', '.join(sorted(hints))}")
                try:
                    changes[key] = _coerce(f"{name}.{key}", value, hints[key])
                except UserError as exc:
                    raise UserError(f"{source}: {exc}") from None
            sections[name] = replace(sections[name], **changes)
        out = TrainConfig(**sections)
        try:
            out.validate()
        except UserError as exc:
            raise UserError(f"{source}: {exc}") from None
        return out

    def with_overrides(self, pairs: dict[str, Any], source: str = "command line") -> TrainConfig:
        """Overrides given as `{"ppo.clip": 0.1, ...}` (dotted keys)."""
        nested: dict[str, dict[str, Any]] = {}
        for dotted, value in pairs.items():
            section, _, key = dotted.partition(".")
            if not key:
                raise UserError(f"{source}: {dotted!r} is not section.key (sections: {', '.join(SECTIONS)})")
            nested.setdefault(section, {})[key] = value
        return self.merged(nested, source)

    def flat(self) -> dict[str, Any]:
        """`{"section.key": value}` of every field."""
        return {f"{s}.{k}": v for s, sec in self.to_dict().items() for k, v in sec.items()}

    def diff(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """Keys whose values differ: `{key: (self's, other's)}`."""
        a, b = self.flat(), other.flat()
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


def builtin_configs() -> list[str]:
    """Names of the shipped training presets (`tprl_sumo/data/configs/*.toml`: paper, tuned)."""
    from tprl_sumo.data import CONFIGS_DIR

    return sorted(f.stem for f in CONFIGS_DIR.glob("*.toml"))


def resolve_config(path: str | Path) -> Path:
    """The file a `--config` argument names: an existing path as given, else a built-in preset by name."""
    p = Path(path)
    if p.is_file() or p.suffix or len(p.parts) != 1:  # a file, or a path meant as one
        return p
    from tprl_sumo.data import CONFIGS_DIR

    builtin = CONFIGS_DIR / f"{p.name}.toml"
    if builtin.is_file():
        return builtin
    raise UserError(f"--config {path}: no such file and no built-in preset of that name (built-in: "
                    f"{', '.join(builtin_configs())})")


def read_toml_file(path: str | Path, what: str, name: str | None = None) -> dict[str, Any]:
    """A TOML file's table; a missing, unreadable or malformed file is a `UserError` naming it (as `name`, default
    the path) and `what` it is (e.g. "config file")."""
    p = Path(path)
    name = name or str(p)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise UserError(f"{name}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{name}: cannot read {what} ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{name}: not valid TOML ({exc})") from None


def load_config(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    """`base` (defaults) updated from a TOML file with sections [run], [env], [ppo], [ddqn]; `path` may name a
    built-in preset (`paper`, `tuned`: tprl_sumo/data/configs/)."""
    p = resolve_config(path)
    return (base or TrainConfig()).merged(read_toml_file(p, "config file"), source=str(p))


def parse_value(text: str) -> Any:
    """A `--set` value: TOML syntax (`0.1`, `true`, `[64, 64]`, `"x"`), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


# -------------------------------------------------------------------------------------------- checking
@cache
def _hints(cls: type) -> dict[str, Any]:
    hints = get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


def _coerce(key: str, value: Any, hint: Any) -> Any:
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _bad(key, "true or false", value)
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _bad(key, "an integer", value)
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _bad(key, "a number", value)
    if hint is str:
        if isinstance(value, str):
            return value
        raise _bad(key, "a string", value)
    if getattr(hint, "__origin__", None) is list:
        if isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return list(value)
        raise _bad(key, "a list of integers, e.g. [64, 32]", value)
    raise TypeError(f"unsupported config type {hint!r} for {key}")  # a bug in this module, not user input


def _choice(key: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise _bad(key, f"one of {', '.join(allowed)}", value)


def _int_range(key: str, value: int, lo: int, hi: int | None = None) -> None:
    if value < lo or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise _bad(key, f"an integer {rng}", value)


def _positive(key: str, value: float) -> None:
    if not (value > 0.0 and math.isfinite(value)):
        raise _bad(key, "a number > 0", value)


def _nonneg(key: str, value: float) -> None:
    if not (value >= 0.0 and math.isfinite(value)):
        raise _bad(key, "a number >= 0", value)


def _unit(key: str, value: float, closed: bool = False) -> None:
    ok = 0.0 <= value <= 1.0 if closed else 0.0 < value <= 1.0
    if not ok:
        raise _bad(key, "a number in [0, 1]" if closed else "a number in (0, 1]", value)


def _layers(key: str, value: list[int]) -> None:
    if not value or any(v < 1 for v in value):
        raise _bad(key, "a non-empty list of positive layer sizes", value)


# ------------------------------------------------------------------------------------------------ docs
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal after `name: type = default`)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:]):
        if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def _default(f) -> Any:
    if f.default is not MISSING:
        return f.default
    return f.default_factory()  # type: ignore[misc]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def config_reference() -> str:
    """Markdown tables of every config field (key, default, meaning), generated from the docstrings."""
    out = []
    for name, cls in SECTIONS.items():
        docs = field_docs(cls)
        out.append(f"### [{name}] — {(cls.__doc__ or '').strip()}\n")
        out.append("| key | default | meaning |")
        out.append("| --- | --- | --- |")
        for f in fields(cls):
            out.append(f"| `{name}.{f.name}` | `{_toml_value(_default(f))}` | "
                       f"{docs.get(f.name, '').replace('|', '&#124;')} |")
        out.append("")
    return "\n".join(out)
