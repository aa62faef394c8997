"""`tprl evaluate`: a frozen policy drives the test scenario; metrics, per-step trace and recording to DIR.

POLICY is a training run directory, a checkpoint file, or one of the hand-written baselines:
`rule` (the paper's rule-based reference), `keep` (never change lanes), `sumo` (SUMO's own driver models).
A learned policy acts with the time-period variant it was trained with (every N steps for tprl / tprl-mean /
period-skip, every step for no-skip) on the observation it was trained on; the baselines act every step.

DIR gets: metrics.json (the paper's test metrics, exactly `METRIC_KEYS`), eval.json (what was evaluated,
per-ego details), trace.csv (per simulation step and ego: command, acceptance, refusal reason, executing,
emergency brake, lane, every label and rule verdict), events.json (violations, commands, lane changes,
emergency brakes), plans.json (accepted lane-change trajectories) and recording/ (steps.csv, fcd.xml,
meta.json, scenario.toml: what `tprl replay export` reads).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.envs.core import EnvConfig, TPRLParallelEnv, observation_size
from tprl_sumo.envs.episode import run_episode
from tprl_sumo.errors import UserError
from tprl_sumo.evaluation.metrics import METRIC_KEYS, compute_metrics
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import KeepPolicy, RulePolicy
from tprl_sumo.scenario import Scenario

__all__ = ["evaluate", "BASELINES", "ACTIONS"]

BASELINES = ("rule", "keep", "sumo")
#: how a learned policy picks commands in a test: argmax, or drawn as in training
ACTIONS = ("greedy", "sample")


class _Controller:
    """Chooses each agent's action; `variant`, `observation` say how the env must be built for it."""

    variant = "no-skip"
    observation = "paper"
    k_nearest = 2
    ego_driver = "planner"
    name = ""
    info: dict[str, Any] = {}

    def act(self, env: TPRLParallelEnv, agent: str, obs) -> int:
        return 0


class _Baseline(_Controller):
    def __init__(self, name: str) -> None:
        self.name = name
        self.policy = {"rule": RulePolicy(), "keep": KeepPolicy()}.get(name)
        if name == "sumo":
            self.ego_driver = "sumo"
        self.info = {"kind": "baseline", "policy": name}

    def act(self, env: TPRLParallelEnv, agent: str, obs) -> int:
        if self.policy is None:
            return 0
        drv = env.driver(agent)
        if not isinstance(drv, PlannerDriver) or drv.world is None:
            return 0
        return int(self.policy.act(env.world, agent, drv))


class _Learned(_Controller):
    def __init__(self, path: Path, scenario: Scenario, actions: str = "greedy", seed: int = 0) -> None:
        from tprl_sumo.agents.policy import load_policy

        self.policy = load_policy(path)
        p = self.policy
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

    def act(self, env: TPRLParallelEnv, agent: str, obs) -> int:
        if obs.shape[-1] != self.policy.obs_size:
            raise UserError(f"{self.name}: policy expects {self.policy.obs_size} observations, the env gives "
                            f"{obs.shape[-1]}")
        if self.actions == "sample":
            return self.policy.sample(obs, self.rng)
        return int(self.policy.act(obs))


def _controller(policy: str, scenario: Scenario, actions: str = "greedy", seed: int = 0) -> _Controller:
    if actions not in ACTIONS:
        raise UserError(f"--actions: must be one of {', '.join(ACTIONS)} (got {actions!r})")
    if policy in BASELINES:
        if actions != "greedy":
            raise UserError(f"--actions {actions}: only learned policies sample; {policy!r} is a fixed baseline")
        return _Baseline(policy)
    path = Path(policy)
    if not path.exists():
        raise UserError(f"POLICY {policy!r}: no such run directory or checkpoint file, and not one of "
                        f"{', '.join(BASELINES)}")
    return _Learned(path, scenario, actions, seed)


def evaluate(
    policy: str,
    scenario_path: str | Path,
    out_dir: str | Path,
    laps: int | None = 10,
    seed: int | None = None,
    progress: bool = True,
    actions: str = "greedy",
) -> dict[str, Any]:
    """Run the evaluation and write DIR (atomically: into a temporary sibling, then renamed). Returns metrics.

    `actions`: how a learned policy picks its commands: `greedy` (argmax, the deployed controller) or `sample`
    (as in training: PPO from its distribution, DDQN epsilon-greedy at eps_end), seeded from `seed`.
    """
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out}: directory exists and is not empty; choose a new directory")
    sc = scenario_mod.load(scenario_path)
    if laps is not None:
        if laps < 1:
            raise UserError(f"--laps: must be >= 1 (got {laps})")
        sc = replace(sc, episode=replace(sc.episode, ego_laps=laps))
    if seed is not None:
        sc = replace(sc, seed=seed)
    ctl = _controller(policy, sc, actions, sc.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        metrics = _run(ctl, sc, tmp, progress)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return metrics


def _run(ctl: _Controller, sc: Scenario, tmp: Path, progress: bool) -> dict[str, Any]:
    rules = [r.name for r in sc.rules]
    cfg = EnvConfig(variant=ctl.variant, observation=ctl.observation, k_nearest=ctl.k_nearest,
                    ego_driver=ctl.ego_driver)
    ep = run_episode(sc, cfg, ctl.act, tmp, seed=sc.seed, progress=progress,
                     desc=f"evaluate {ctl.name or ctl.info.get('policy', '')}", meta={"evaluation": ctl.info})
    metrics = compute_metrics(ep.trace, rules, laps_completed=ep.laps_completed, time_cost_s=ep.time_cost_s,
                              collisions=ep.collisions, sim_steps=ep.sim_steps)
    assert tuple(metrics) == METRIC_KEYS
    (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2))
    info = {
        "policy": ctl.info,
        "scenario": sc.name,
        "scenario_path": str(sc.path) if sc.path else None,
        "seed": sc.seed,
        "laps": sc.episode.ego_laps,
        "variant": ctl.variant,
        "ego_driver": ctl.ego_driver,
        "rule_compliance_by_ego": ep.compliance,
        "egos": ep.per_ego,
        "notes": "emergency_brakes counts our planner's brake; with the sumo baseline there is none (0).",
    }
    (tmp / "eval.json").write_text(json.dumps(info, indent=2))
    return metrics
