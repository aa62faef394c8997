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

import csv
import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.envs.core import EnvConfig, TPRLParallelEnv, observation_size
from tprl_sumo.errors import UserError
from tprl_sumo.evaluation.metrics import METRIC_KEYS, compute_metrics
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import KeepPolicy, RulePolicy
from tprl_sumo.rules import KNOWN_ATOMS
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.recording import Recorder

__all__ = ["evaluate", "BASELINES"]

BASELINES = ("rule", "keep", "sumo")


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
    def __init__(self, path: Path, scenario: Scenario) -> None:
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
        self.info = {"kind": "learned", "path": str(path), "algo": p.algo, "variant": p.variant,
                     "train_scenario": p.scenario, "seed": p.config.get("run", {}).get("seed"), "epoch": p.epoch}

    def act(self, env: TPRLParallelEnv, agent: str, obs) -> int:
        if obs.shape[-1] != self.policy.obs_size:
            raise UserError(f"{self.name}: policy expects {self.policy.obs_size} observations, the env gives "
                            f"{obs.shape[-1]}")
        return int(self.policy.act(obs))


def _controller(policy: str, scenario: Scenario) -> _Controller:
    if policy in BASELINES:
        return _Baseline(policy)
    path = Path(policy)
    if not path.exists():
        raise UserError(f"POLICY {policy!r}: no such run directory or checkpoint file, and not one of "
                        f"{', '.join(BASELINES)}")
    return _Learned(path, scenario)


class _Tracer:
    """Collects the per-step trace rows, lap finish times and events while the env runs."""

    def __init__(self, rules: list[str], laps: int | None) -> None:
        self.rules = rules
        self.laps = laps
        self.rows: list[dict[str, Any]] = []
        self.finish_time: dict[str, float] = {}

    def __call__(self, env: TPRLParallelEnv, step_rewards: dict) -> None:
        world = env.world
        assert world is not None
        step = world.session.step_count
        t = round(world.time, 6)
        for a in env.possible_agents:
            st = world.states[a]
            sr = step_rewards.get(a)
            if sr is None:
                continue
            drv = env.driver(a)
            cmd = env.commands_this_step.get(a)
            row: dict[str, Any] = {
                "step": step, "time": t, "ego": a, "x": round(st.x, 5), "y": round(st.y, 5), "s": round(st.s, 5),
                "d": round(st.d, 5), "lane": st.lane, "speed": round(st.speed, 5),
                "command": "", "accepted": "", "refusal": "",
                "executing": int(bool(getattr(drv, "world", None) is not None and drv.executing)),
                "emergency_brake": int(bool(getattr(getattr(drv, "brake", None), "active", False))),
            }
            if cmd is not None and cmd[1] is not None:
                row["command"], row["accepted"] = cmd[0], int(bool(cmd[1]))
                row["refusal"] = "" if cmd[1] else cmd[2]
            for atom in sorted(KNOWN_ATOMS):
                row[f"label_{atom}"] = int(bool(sr.labels.get(atom, False)))
            for r in self.rules:
                row[f"violated_{r}"] = int(r in sr.violated)
            self.rows.append(row)
            if self.laps is not None and a not in self.finish_time and st.laps >= self.laps:
                self.finish_time[a] = world.time


def evaluate(
    policy: str,
    scenario_path: str | Path,
    out_dir: str | Path,
    laps: int | None = 10,
    seed: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the evaluation and write DIR (atomically: into a temporary sibling, then renamed). Returns metrics."""
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out}: directory exists and is not empty; choose a new directory")
    sc = scenario_mod.load(scenario_path)
    if laps is not None:
        if laps < 1:
            raise UserError(f"--laps: must be >= 1 (got {laps})")
        sc = replace(sc, episode=replace(sc.episode, ego_laps=laps))
    ctl = _controller(policy, sc)
    if seed is not None:
        sc = replace(sc, seed=seed)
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
    rec_dir = tmp / "recording"
    rec_dir.mkdir()
    env = TPRLParallelEnv(sc, cfg, fcd_file=str(rec_dir / "fcd.xml"))
    recorder = Recorder(rec_dir)
    tracer = _Tracer(rules, sc.episode.ego_laps)
    env.listeners.append(recorder)
    env.step_hooks.append(tracer)
    total = sc.episode.max_time
    try:
        obs, _ = env.reset(seed=sc.seed)
        world = env.world
        assert world is not None
        with tqdm(total=total, unit="sim s", disable=not progress, leave=False,
                  desc=f"evaluate {ctl.name or ctl.info.get('policy', '')}",
                  bar_format="{desc}: {bar}| {n:.0f}/{total_fmt} sim s [{elapsed}<{remaining}]") as bar:
            last = world.time
            while env.agents:
                actions = {a: ctl.act(env, a, obs[a]) for a in env.agents}
                obs, *_ = env.step(actions)
                if world.time - last >= 1.0:
                    bar.update(world.time - last)
                    last = world.time
        book = env.rule_book
        assert book is not None
        egos = [v.id for v in sc.egos]
        laps_done = sum(min(world.states[a].laps, sc.episode.ego_laps or world.states[a].laps) for a in egos)
        ends = []
        for a in egos:
            st = world.states[a]
            start = st.departed_at if st.departed_at is not None else world.time
            ends.append(tracer.finish_time.get(a, world.time) - start)
        metrics = compute_metrics(tracer.rows, rules, laps_completed=laps_done, time_cost_s=max(ends),
                                  collisions=len(world.collisions), sim_steps=world.session.step_count)
        assert tuple(metrics) == METRIC_KEYS
        _write_outputs(tmp, env, ctl, sc, tracer, book, metrics, recorder)
        return metrics
    finally:
        env.close()


def _write_outputs(tmp: Path, env: TPRLParallelEnv, ctl: _Controller, sc: Scenario, tracer: _Tracer, book,
                   metrics: dict, recorder: Recorder) -> None:
    world = env.world
    assert world is not None
    if tracer.rows:
        with (tmp / "trace.csv").open("w", newline="") as fh:
            cols = list(tracer.rows[0])
            w = csv.writer(fh)
            w.writerow(cols)
            w.writerows([r[c] for c in cols] for r in tracer.rows)
    commands, brakes, plans = [], [], []
    per_ego = {}
    for a in env.possible_agents:
        drv = env.driver(a)
        for e in getattr(drv, "events", []):
            item = {"time": round(e.time, 4), "ego": a, "kind": e.kind, "detail": e.detail}
            (brakes if e.kind == "emergency_brake" else commands).append(item)
        for t0, traj in getattr(drv, "plans", []):
            plans.append({"ego": a, "time": round(t0, 4), "t": [round(float(x), 4) for x in traj.t],
                          "x": [round(float(x), 5) for x in traj.x], "y": [round(float(x), 5) for x in traj.y]})
        st = world.states[a]
        per_ego[a] = {"laps": st.laps, "departed_at_s": st.departed_at,
                      "finished_at_s": tracer.finish_time.get(a),
                      "driver": drv.stats() if hasattr(drv, "stats") else {"driver": "sumo"}}
    events = {
        "violations": [{"ego": e.ego, "rule": e.rule, "step": e.step, "time": round(e.time, 4)}
                       for e in book.events()],
        "commands": commands,
        "emergency_brakes": brakes,
    }
    (tmp / "events.json").write_text(json.dumps(events, indent=1))
    (tmp / "plans.json").write_text(json.dumps(plans))
    (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2))
    info = {
        "policy": ctl.info,
        "scenario": sc.name,
        "scenario_path": str(sc.path) if sc.path else None,
        "seed": sc.seed,
        "laps": sc.episode.ego_laps,
        "variant": ctl.variant,
        "ego_driver": ctl.ego_driver,
        "rule_compliance_by_ego": book.compliance(),
        "egos": per_ego,
        "notes": "emergency_brakes counts our planner's brake; with the sumo baseline there is none (0).",
    }
    (tmp / "eval.json").write_text(json.dumps(info, indent=2))
    recorder.write(world, {"evaluation": ctl.info})
