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

from dataclasses import replace
from pathlib import Path
from typing import Any

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.policy import ACTIONS, PolicyController
from tprl_sumo.envs.controllers import BASELINES, BaselineController, Controller
from tprl_sumo.envs.episode import evaluate_episode
from tprl_sumo.errors import UserError
from tprl_sumo.scenario import Scenario

__all__ = ["evaluate", "make_controller", "BASELINES", "ACTIONS"]


def make_controller(policy: str, scenario: Scenario, actions: str = "greedy", seed: int = 0) -> Controller:
    """The controller POLICY names: a baseline (`BASELINES`), or a run directory / checkpoint file."""
    if actions not in ACTIONS:
        raise UserError(f"--actions: must be one of {', '.join(ACTIONS)} (got {actions!r})")
    if policy in BASELINES:
        if actions != "greedy":
            raise UserError(f"--actions {actions}: only learned policies sample; {policy!r} is a fixed baseline")
        return BaselineController(policy)
    path = Path(policy)
    if not path.exists():
        raise UserError(f"POLICY {policy!r}: no such run directory or checkpoint file, and not one of "
                        f"{', '.join(BASELINES)}")
    return PolicyController(path, scenario, actions, seed)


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
    return evaluate_episode(make_controller(policy, sc, actions, sc.seed), sc, out, progress=progress)
