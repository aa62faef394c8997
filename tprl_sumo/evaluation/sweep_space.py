"""The search space of `tprl sweep`: which config keys a sweep varies and over which ranges or choices.

A built-in space per algo (`default_space`) or a `--space FILE` TOML (`load_space`); either is checked against
the sweep's base config (`check_space`) before anything runs, with errors naming the key.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tprl_sumo.agents.config import SECTIONS, TrainConfig, read_toml_file
from tprl_sumo.errors import UserError

if TYPE_CHECKING:
    import optuna

__all__ = ["Param", "default_space", "load_space", "check_space", "FIXED_KEYS", "EXECUTION_KEYS"]

#: keys a sweep does not search: its own options set them, or they say how a run executes, not what it learns
FIXED_KEYS = {
    "run.algo": "--algo", "run.seed": "--seed", "run.epochs": "--epochs",
    "run.steps_per_epoch": "--steps-per-epoch", "env.scenario": "--scenario", "env.variant": "--variant",
}
EXECUTION_KEYS = frozenset({"run.progress", "run.tensorboard", "run.record_every", "run.collector",
                            "run.collectors", "run.ray", "run.torch_threads", "env.workers"})


@dataclass(frozen=True)
class Param:
    """One searched config key: a float or int range (log-uniform when `log`) or a list of choices.

    Choices that are lists (`ppo.hidden`) are kept in Optuna as their JSON text (its categorical values must be
    scalars) and turned back into lists for the config."""

    key: str
    kind: str  # float | int | choice
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self) -> optuna.distributions.BaseDistribution:
        from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

        if self.kind == "choice":
            return CategoricalDistribution([_encode(c) for c in self.choices])
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log,  # type: ignore[arg-type]
                                   step=int(self.step or 1))
        return FloatDistribution(self.low, self.high, log=self.log, step=self.step)  # type: ignore[arg-type]

    def value(self, raw: Any) -> Any:
        """The config value of Optuna's `raw` parameter value."""
        return _decode(raw) if self.kind == "choice" else raw

    def to_dict(self) -> dict[str, Any]:
        if self.kind == "choice":
            return {"choices": list(self.choices)}
        d: dict[str, Any] = {"low": self.low, "high": self.high}
        if self.log:
            d["log"] = True
        if self.step is not None:
            d["step"] = self.step
        if self.kind == "int":
            d["int"] = True
        return d


def _encode(choice: Any) -> Any:
    return json.dumps(choice) if isinstance(choice, list) else choice


def _decode(raw: Any) -> Any:
    return json.loads(raw) if isinstance(raw, str) and raw.startswith("[") else raw


_PPO_SPACE: dict[str, dict[str, Any]] = {
    "ppo.policy_lr": {"low": 1e-4, "high": 3e-3, "log": True},
    "ppo.value_lr": {"low": 1e-4, "high": 3e-3, "log": True},
    "ppo.entropy_coeff": {"low": 0.0, "high": 0.02},
    "ppo.gamma": {"low": 0.9, "high": 0.999},
    "ppo.gae_lambda": {"low": 0.8, "high": 1.0},
    "ppo.clip": {"low": 0.1, "high": 0.3},
    "ppo.train_iters": {"low": 10, "high": 120, "log": True},
    "ppo.minibatch": {"low": 16, "high": 128, "log": True},
    "ppo.target_kl": {"low": 0.005, "high": 0.05, "log": True},
    # "run.reward_scale": 0.1 to 10 x the base config's, added in `default_space`
}
_DDQN_SPACE: dict[str, dict[str, Any]] = {
    "ddqn.lr": {"low": 1e-4, "high": 3e-3, "log": True},
    "ddqn.gamma": {"low": 0.9, "high": 0.999},
    "ddqn.batch_size": {"low": 32, "high": 256, "log": True},
    "ddqn.eps_end": {"low": 0.01, "high": 0.1, "log": True},
    # "ddqn.eps_anneal_sim_steps": 5 % to 50 % of the sweep's training length, added in `default_space`
    "ddqn.tau": {"low": 1e-3, "high": 0.05, "log": True},
    "ddqn.updates_per_sample": {"low": 0.25, "high": 2.0, "log": True},
    # "run.reward_scale": 0.1 to 10 x the base config's, added in `default_space`
}


def default_space(base: TrainConfig) -> dict[str, Param]:
    """The built-in search space of `base.run.algo` (ranges around the paper's / the trainer's defaults; the
    reward scale around the base config's, since a preset's reward can be 300 times the paper's)."""
    if base.run.algo == "ppo":
        raw = dict(_PPO_SPACE)
    else:
        raw = dict(_DDQN_SPACE)
        total = base.run.epochs * base.run.steps_per_epoch  # [sim steps] of one trial
        low = max(1, total // 20)
        raw["ddqn.eps_anneal_sim_steps"] = {"low": low, "high": max(low + 1, total // 2), "log": True}
    scale = base.run.reward_scale
    raw["run.reward_scale"] = {"low": 0.1 * scale, "high": 10.0 * scale, "log": True}
    return check_space(raw, base, source="the built-in space")


def load_space(path: str | Path, base: TrainConfig) -> dict[str, Param]:
    """A `--space` TOML file: `"ppo.policy_lr" = {low = 1e-4, high = 3e-3, log = true}`,
    `"ppo.activation" = {choices = ["tanh", "relu"]}`, `"ppo.train_iters" = {low = 10, high = 80, int = true}`
    (dotted keys quoted, or as [ppo] tables), checked against `base`."""
    p = Path(path)
    raw = read_toml_file(p, "space file", name=f"--space {p}")
    flat: dict[str, Any] = {}

    def walk(prefix: str, table: dict[str, Any]) -> None:
        for k, v in table.items():
            key = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict) and not (set(v) & {"low", "high", "choices"}) and v:
                walk(key, v)
            else:
                flat[key] = v

    walk("", raw)
    if not flat:
        raise UserError(f"--space {p}: no parameters (expected e.g. \"ppo.policy_lr\" = {{low = 1e-4, high = 3e-3, "
                        f"log = true}})")
    return check_space(flat, base, source=f"--space {p}")


_SPEC_FIELDS = ("low", "high", "log", "int", "step", "choices")


def check_space(raw: dict[str, Any], base: TrainConfig, source: str) -> dict[str, Param]:
    """Each `{key: {low, high, log, int, step} | {choices}}` as a `Param`; every bound and choice must be a
    valid value of `key` in `base` (errors name the key, what was expected and what was given)."""
    flat = base.flat()
    space: dict[str, Param] = {}
    for key, spec in raw.items():
        where = f"{source}: {key}"
        if key not in flat:
            section = key.partition(".")[0]
            names = sorted(k.partition(".")[2] for k in flat if k.startswith(section + "."))
            hint = (f"[{section}] has {', '.join(names)}" if section in SECTIONS
                    else f"expected SECTION.KEY with SECTION one of {', '.join(SECTIONS)}")
            raise UserError(f"{where}: not a config key ({hint})")
        if key in FIXED_KEYS:
            raise UserError(f"{where}: set by the sweep's {FIXED_KEYS[key]} option, not searchable")
        if key in EXECUTION_KEYS:
            raise UserError(f"{where}: says how a run executes, not what it learns; fix it with --set instead")
        section = key.partition(".")[0]
        if section in ("ppo", "ddqn") and section != base.run.algo:
            raise UserError(f"{where}: does nothing with --algo {base.run.algo} (search {base.run.algo}.* keys)")
        if not isinstance(spec, dict):
            raise UserError(f"{where}: expected a table {{low = .., high = ..}} or {{choices = [..]}} (got {spec!r})")
        unknown = set(spec) - set(_SPEC_FIELDS)
        if unknown:
            raise UserError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}; expected "
                            f"{', '.join(_SPEC_FIELDS)}")
        default = flat[key]
        if "choices" in spec:
            space[key] = _choice_param(where, key, spec, base)
        else:
            space[key] = _range_param(where, key, spec, default)
        for v in ([space[key].low, space[key].high] if space[key].kind != "choice" else space[key].choices):
            try:
                base.with_overrides({key: v}, source=source)
            except UserError as exc:
                raise UserError(f"{where}: {v!r} is not a valid value ({exc})") from None
    return space


def _choice_param(where: str, key: str, spec: dict[str, Any], base: TrainConfig) -> Param:
    choices = spec["choices"]
    if set(spec) - {"choices"}:
        raise UserError(f"{where}: choices cannot be combined with {', '.join(sorted(set(spec) - {'choices'}))}")
    if not isinstance(choices, list) or not choices:
        raise UserError(f"{where}: choices must be a non-empty list (got {choices!r})")
    if len({json.dumps(c) for c in choices}) != len(choices):
        raise UserError(f"{where}: choices repeat a value ({choices!r})")
    return Param(key, "choice", choices=tuple(choices))


def _number(where: str, name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"{where}: {name} must be a finite number (got {v!r})")
    return v


def _range_param(where: str, key: str, spec: dict[str, Any], default: Any) -> Param:
    is_int = isinstance(default, int) and not isinstance(default, bool)
    is_float = isinstance(default, float)
    if not (is_int or is_float):
        raise UserError(f"{where}: a {type(default).__name__} key takes {{choices = [..]}}, not a range")
    if "low" not in spec or "high" not in spec:
        raise UserError(f"{where}: a range needs both low and high (got {', '.join(sorted(spec)) or 'neither'})")
    if "int" in spec and not isinstance(spec["int"], bool):
        raise UserError(f"{where}: int must be true or false (got {spec['int']!r})")
    if spec.get("int") and not is_int:
        raise UserError(f"{where}: int = true, but {key} is a number (a float); drop int = true")
    if "log" in spec and not isinstance(spec["log"], bool):
        raise UserError(f"{where}: log must be true or false (got {spec['log']!r})")
    low, high = _number(where, "low", spec["low"]), _number(where, "high", spec["high"])
    step = _number(where, "step", spec["step"]) if "step" in spec else None
    log = bool(spec.get("log", False))
    if is_int:
        for name, v in (("low", low), ("high", high), ("step", step)):
            if v is not None and float(v) != int(v):
                raise UserError(f"{where}: {key} is an integer, so {name} must be one (got {v!r})")
        low, high = int(low), int(high)
        step = int(step) if step is not None else None
    else:
        low, high = float(low), float(high)
        step = float(step) if step is not None else None
    if not low < high:
        raise UserError(f"{where}: expected low < high (got low = {low!r}, high = {high!r})")
    if log and low <= 0:
        raise UserError(f"{where}: log = true needs low > 0 (got {low!r})")
    if step is not None and (step <= 0 or log):
        raise UserError(f"{where}: step must be > 0 and cannot be combined with log = true (got step = {step!r})")
    return Param(key, "int" if is_int else "float", low=low, high=high, log=log, step=step)
