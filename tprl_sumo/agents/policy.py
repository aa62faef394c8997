"""Trained policies on disk: the MLP both trainers use, the policy record they save, and `load_policy`.

A policy record is a plain dict (saved with `torch.save`, read with `weights_only=True`):
`format`, `version`, `algo`, `variant`, `scenario` (name), `obs_size`, `n_actions`, `rule_names`, `hidden`,
`activation`, `state_dict` (the net: PPO policy logits or DDQN Q-values; the action is the argmax of either),
`epoch`, `config` (the resolved training config), `build` (the tprl-sumo version and the git commit of the
code that trained it) and `scenario_sha256` (of the training scenario file; `tprl export` checks it and writes
both into its sidecar). `RUN_DIR/policy.pt` is one; every checkpoint holds one under the key `policy`.
"""

from __future__ import annotations

import functools
import hashlib
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torchrl.modules import MLP

from tprl_sumo.envs.controllers import Controller
from tprl_sumo.envs.core import EnvConfig, TPRLParallelEnv, observation_size
from tprl_sumo.errors import UserError
from tprl_sumo.layout import RunDir
from tprl_sumo.planning.commands import N_COMMANDS
from tprl_sumo.scenario import Scenario

__all__ = ["build_mlp", "mlp_inference", "policy_record", "LoadedPolicy", "load_policy", "PolicyController",
           "POLICY_FORMAT", "ACTIONS", "source_build", "scenario_sha256"]

POLICY_FORMAT = "tprl-policy"
POLICY_VERSION = 1
#: how a learned policy picks commands in a test: argmax, or drawn as in training
ACTIONS = ("greedy", "sample")
_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
_REQUIRED = ("algo", "variant", "scenario", "obs_size", "n_actions", "rule_names", "hidden", "activation",
             "state_dict")


def build_mlp(in_size: int, out_size: int, hidden: list[int] | tuple[int, ...], activation: str) -> MLP:
    """The MLP of both trainers and of `load_policy` (one builder, so saved weights always fit)."""
    return MLP(in_features=in_size, out_features=out_size, num_cells=list(hidden),
               activation_class=_ACTIVATIONS[activation])


def mlp_inference(net: nn.Module):
    """`net`'s forward as one function of a tensor, without the per-layer module calls [same arithmetic].

    For one observation a step (no-skip acts 20000 times an epoch) the module machinery of five layers costs
    about as much as their arithmetic. The function reads the live parameters, so it follows training and
    `load_state_dict`. Layers other than Linear / Tanh / ReLU / ELU fall back to `net` itself.
    """
    layers = list(net.children()) if isinstance(net, nn.Sequential) else None
    # (function, the Linear's parameter dict or None): the live weight and bias are read from the module's own
    # dict at each call (training and load_state_dict update them in place, a new Parameter replaces the entry),
    # without `Module.__getattr__`'s fallback lookup
    ops: list[tuple[Callable[..., torch.Tensor], dict | None]] = []
    for layer in layers or []:
        if type(layer) is nn.Linear:
            ops.append((torch.nn.functional.linear, layer._parameters))
        elif type(layer) is nn.Tanh:
            ops.append((torch.tanh, None))
        elif type(layer) is nn.ReLU and not layer.inplace:
            ops.append((torch.relu, None))
        elif type(layer) is nn.ELU and not layer.inplace:
            ops.append((functools.partial(torch.nn.functional.elu, alpha=layer.alpha), None))
        else:
            return net
    if not ops:
        return net

    def forward(x: torch.Tensor) -> torch.Tensor:
        for fn, p in ops:
            x = fn(x) if p is None else fn(x, p["weight"], p["bias"])
        return x

    return forward


@functools.lru_cache(maxsize=1)
def source_build() -> dict[str, Any]:
    """What code this process runs: {"tprl_sumo": version, "commit": the git commit of the checkout the package
    is imported from (None for an installed wheel or without git), "dirty": tracked files modified (or None)}."""
    from tprl_sumo import __version__

    root = Path(__file__).resolve().parents[2]  # the checkout holding tprl_sumo/ (site-packages for a wheel)

    def git(*args: str) -> str | None:
        try:
            res = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    commit = dirty = None
    top = git("rev-parse", "--show-toplevel")
    # only the package's own checkout: an installed package may sit inside some other repository
    if top is not None and Path(top).resolve() == root and (root / "pyproject.toml").is_file():
        commit = git("rev-parse", "HEAD")
        status = git("status", "--porcelain", "--untracked-files=no")
        dirty = None if status is None else bool(status)
    return {"tprl_sumo": __version__, "commit": commit, "dirty": dirty}


def policy_record(net: nn.Module, *, algo: str, variant: str, scenario: str, obs_size: int,
                  rule_names: list[str], hidden: list[int], activation: str, epoch: int,
                  config: dict[str, Any]) -> dict[str, Any]:
    """What `load_policy` needs, as a dict of plain values and CPU tensors."""
    return {
        "format": POLICY_FORMAT,
        "version": POLICY_VERSION,
        "algo": algo,
        "variant": variant,
        "scenario": scenario,
        "obs_size": int(obs_size),
        "n_actions": N_COMMANDS,
        "rule_names": list(rule_names),
        "hidden": list(hidden),
        "activation": activation,
        "epoch": int(epoch),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "config": config,
        "build": dict(source_build()),
        "scenario_sha256": scenario_sha256(config.get("env", {}).get("scenario")),
    }


def scenario_sha256(scenario: str | None) -> str | None:
    """SHA-256 of the scenario file a config names (None if it names none or it cannot be read): `tprl export`
    checks that the file it folds the observation scaling from is still the one the policy was trained on."""
    if not scenario:
        return None
    from tprl_sumo.scenario import resolve_path

    try:
        return hashlib.sha256(resolve_path(scenario).read_bytes()).hexdigest()
    except OSError:
        return None


@dataclass
class LoadedPolicy:
    """A trained high-level policy for evaluation: `act(obs) -> 0 stay | 1 left | 2 right` (argmax), or
    `sample(obs, rng)` the way it acted in training (PPO: from its softmax; DDQN: epsilon-greedy at eps_end).

    `obs` is the env's scaled observation (`TPRLParallelEnv` observations, float32 of `obs_size`).
    """

    net: nn.Module
    algo: str
    variant: str
    scenario: str
    obs_size: int
    rule_names: list[str]
    epoch: int
    config: dict[str, Any]
    path: Path
    meta: dict[str, Any] = field(default_factory=dict)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """Action scores (PPO: logits; DDQN: Q-values) of one observation [n] or a batch [B, n]."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_size:
            raise UserError(f"{self.path}: the policy expects observations of size {self.obs_size} "
                            f"(got shape {tuple(x.shape)}); was it trained with another observation setting?")
        with torch.no_grad():
            return self.net(torch.from_numpy(x)).numpy()

    def act(self, obs: np.ndarray) -> int:
        """The greedy action of one observation."""
        x = np.asarray(obs)
        if x.ndim != 1:
            raise UserError(f"{self.path}: act() takes one observation of shape ({self.obs_size},) "
                            f"(got {tuple(x.shape)}); use act_batch for several")
        return int(np.argmax(self.logits(x)))

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> int:
        """A stochastic action of one observation: PPO draws from softmax(logits) (what Spinning Up's test tool,
        which the paper used, does); DDQN is epsilon-greedy with the run's final `ddqn.eps_end`."""
        scores = self.logits(np.asarray(obs, dtype=np.float32).reshape(-1))
        if self.algo == "ddqn":
            eps = float(self.config.get("ddqn", {}).get("eps_end", 0.05))
            return int(rng.integers(len(scores))) if rng.random() < eps else int(np.argmax(scores))
        z = np.exp(scores - scores.max())
        return int(rng.choice(len(z), p=z / z.sum()))

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions of a batch [B, n] -> int64 [B]."""
        return np.argmax(self.logits(np.atleast_2d(obs)), axis=-1).astype(np.int64)


def _resolve(path: Path) -> Path:
    if not path.exists():
        raise UserError(f"{path}: no such run directory or policy/checkpoint file")
    if path.is_file():
        return path
    run = RunDir(path)
    for cand in (run.policy, run.latest):
        if cand.is_file():
            return cand
    raise UserError(f"{path}: holds neither policy.pt nor checkpoints/latest.pt "
                    f"(not a `tprl train` run directory, or no epoch has finished yet)")


def load_policy(path: str | Path, expected_obs_size: int | None = None) -> LoadedPolicy:
    """Load a trained policy from a run directory (its policy.pt, else checkpoints/latest.pt), a policy.pt
    or a checkpoint file (latest.pt / best.pt). `expected_obs_size` checks it against an env's observation."""
    file = _resolve(Path(path))
    try:
        obj = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a truncated / foreign file
        raise UserError(f"{file}: not a readable policy or checkpoint file ({type(exc).__name__}: {exc})") from None
    rec = obj.get("policy", obj) if isinstance(obj, dict) else None
    if not isinstance(rec, dict) or rec.get("format") != POLICY_FORMAT:
        raise UserError(f"{file}: not a tprl policy or checkpoint (no '{POLICY_FORMAT}' record inside)")
    if rec.get("version") != POLICY_VERSION:
        raise UserError(f"{file}: policy format version {rec.get('version')!r}, this tprl reads {POLICY_VERSION}")
    missing = [k for k in _REQUIRED if k not in rec]
    if missing:
        raise UserError(f"{file}: policy record lacks {', '.join(missing)}")
    obs_size = int(rec["obs_size"])
    if expected_obs_size is not None and obs_size != expected_obs_size:
        raise UserError(f"{file}: policy takes observations of size {obs_size}, the env gives {expected_obs_size} "
                        f"(check env.observation of the run: {rec.get('config', {}).get('env', {})})")
    if rec["activation"] not in _ACTIVATIONS:
        raise UserError(f"{file}: unknown activation {rec['activation']!r}")
    net = build_mlp(obs_size, int(rec["n_actions"]), rec["hidden"], rec["activation"])
    try:
        net.load_state_dict(rec["state_dict"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise UserError(f"{file}: weights do not fit a {obs_size}-{rec['hidden']}-{rec['n_actions']} MLP "
                        f"({str(exc).splitlines()[0]})") from None
    net.eval()
    return LoadedPolicy(net=net, algo=str(rec["algo"]), variant=str(rec["variant"]), scenario=str(rec["scenario"]),
                        obs_size=obs_size, rule_names=list(rec["rule_names"]), epoch=int(rec.get("epoch", -1)),
                        config=dict(rec.get("config", {})), path=file,
                        meta={k: v for k, v in rec.items() if k not in ("state_dict", "config")})


class PolicyController(Controller):
    """A trained policy driving a recorded episode: it acts with the time-period variant it was trained with, on
    the observation it was trained on; `actions` = greedy (argmax) or sample (as in training, seeded)."""

    def __init__(self, path: str | Path, scenario: Scenario, actions: str = "greedy", seed: int = 0) -> None:
        if actions not in ACTIONS:
            raise UserError(f"--actions: must be one of {', '.join(ACTIONS)} (got {actions!r})")
        self.policy = p = load_policy(path)
        self.name = str(path)
        env_cfg = p.config.get("env", {})
        self.variant = p.variant
        self.observation = env_cfg.get("observation", "paper")
        expected = observation_size(EnvConfig(observation=self.observation, k_nearest=self.k_nearest))
        if p.obs_size != expected:
            raise UserError(f"{p.path}: the policy takes observations of size {p.obs_size}, but its "
                            f"'{self.observation}' observation has {expected} values in this version")
        rules = [r.name for r in scenario.rules]
        missing = [r for r in p.rule_names if r not in rules]
        if missing:
            raise UserError(
                f"{path}: the policy was trained with rules {list(p.rule_names)}, but scenario "
                f"{scenario.name!r} has {rules}; missing: {missing}"
            )
        self.actions = actions
        self.rng = np.random.default_rng([int(seed), 7])  # its own stream: the env's RNG stays as with greedy
        self.info = {"kind": "learned", "path": str(path), "algo": p.algo, "variant": p.variant,
                     "train_scenario": p.scenario, "seed": p.config.get("run", {}).get("seed"), "epoch": p.epoch,
                     "actions": actions}

    def act(self, env: TPRLParallelEnv, agent: str, obs: Any) -> int:
        if obs.shape[-1] != self.policy.obs_size:
            raise UserError(f"{self.name}: policy expects {self.policy.obs_size} observations, the env gives "
                            f"{obs.shape[-1]}")
        if self.actions == "sample":
            return self.policy.sample(obs, self.rng)
        return int(self.policy.act(obs))
