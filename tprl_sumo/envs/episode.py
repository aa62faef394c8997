"""One recorded episode of the env with a given action function: the per-step trace, the recording and, with
`evaluate_episode`, the paper's test metrics.

Used by `tprl evaluate` (frozen policies and baselines) and by training runs that record an episode every K
epochs. OUT (an episode directory, `layout.EpisodeDir`) gets:

- recording/: steps.csv, fcd.xml, meta.json, scenario.toml (what `tprl replay export` reads);
- trace.csv: per simulation step and ego: position, lane, speed, command / accepted / refusal reason (at the
  step a command was given), executing, emergency_brake (active), every label `label_<atom>` and rule verdict
  `violated_<rule>`;
- events.json: {"violations": [...], "commands": [...], "emergency_brakes": [...]};
- plans.json: every accepted lane-change trajectory (rear axle, t/x/y);
- metrics.json, eval.json (`evaluate_episode`): the test metrics (`envs.metrics`) and what was evaluated, with
  per ego `sumo_offnet_steps` (steps SUMO had the ego off its network) and `sumo_wrong_lane_steps` (on a SUMO
  lane other than the one our own route position names), as in recording/meta.json (docs/cli.md).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tprl_sumo.envs.controllers import Controller
from tprl_sumo.envs.core import EnvConfig, TPRLParallelEnv
from tprl_sumo.envs.metrics import METRIC_KEYS, compute_metrics
from tprl_sumo.errors import UserError
from tprl_sumo.layout import EpisodeDir
from tprl_sumo.ltl import KNOWN_ATOMS
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.recording import Recorder
from tprl_sumo.sim.world import VehicleState

__all__ = ["StepTracer", "EpisodeResult", "run_episode", "evaluate_episode"]

ActFn = Callable[[TPRLParallelEnv, str, Any], int]


def off_road(st: VehicleState) -> bool:
    """The vehicle's footprint reaches past the road's outer lane borders (its half extent across the road from
    its length, width and heading against the reference line)."""
    lo, hi = st.geometry.road_bounds()
    dpsi = st.psi - st.geometry.frame.heading_at(st.s)
    half = 0.5 * (st.spec.length * abs(math.sin(dpsi)) + st.spec.width * abs(math.cos(dpsi)))
    return st.d - half < lo - 1e-9 or st.d + half > hi + 1e-9


class StepTracer:
    """Collects the per-step trace rows, lap finish times and events while the env runs."""

    def __init__(self, rules: list[str], laps: int | None, robustness: bool = False) -> None:
        self.rules = rules
        self.robustness = robustness  # add a robustness_<rule> column per rule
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
                "off_road": int(off_road(st)),
            }
            if cmd is not None and cmd[1] is not None:
                row["command"], row["accepted"] = cmd[0], int(bool(cmd[1]))
                row["refusal"] = "" if cmd[1] else cmd[2]
            for atom in sorted(KNOWN_ATOMS):
                row[f"label_{atom}"] = int(bool(sr.labels.get(atom, False)))
            for r in self.rules:
                row[f"violated_{r}"] = int(r in sr.violated)
            if self.robustness:  # each rule's robustness at the position judged this step ("": none yet)
                for r in self.rules:
                    value = sr.robustness.get(r, math.nan)
                    row[f"robustness_{r}"] = "" if math.isnan(value) else round(value, 6)
            self.rows.append(row)
            if self.laps is not None and a not in self.finish_time and st.laps >= self.laps:
                self.finish_time[a] = world.time



@dataclass
class EpisodeResult:
    """What an episode produced, beside the files."""

    trace: list[dict[str, Any]]
    laps_completed: int
    time_cost_s: float  # [s] from the (last) ego's departure to its last lap (or to the end)
    collisions: int
    sim_steps: int
    compliance: dict[str, dict[str, float]]
    per_ego: dict[str, Any] = field(default_factory=dict)


def run_episode(scenario: Scenario, config: EnvConfig, act: ActFn, out: Path, seed: int | None = None,
                progress: bool = False, desc: str = "episode", meta: dict | None = None) -> EpisodeResult:
    """Run one episode with `act(env, agent, obs) -> action` for every agent, recording everything to `out`."""
    rules = [r.name for r in scenario.rules]
    rec = EpisodeDir(out).recording
    rec.root.mkdir(parents=True, exist_ok=True)
    env = TPRLParallelEnv(scenario, config, fcd_file=str(rec.fcd))
    recorder = Recorder(rec.root)
    tracer = StepTracer(rules, scenario.episode.ego_laps, robustness=config.rule_robustness)
    env.listeners.append(recorder)
    env.step_hooks.append(tracer)
    try:
        obs, _ = env.reset(seed=seed)
        world = env.world
        assert world is not None
        with tqdm(total=scenario.episode.max_time, unit="sim s", disable=not progress, leave=False, desc=desc,
                  bar_format="{desc}: {bar}| {n:.0f}/{total_fmt} sim s [{elapsed}<{remaining}]") as bar:
            last = world.time
            while env.agents:
                obs, *_ = env.step({a: act(env, a, obs[a]) for a in env.agents})
                if world.time - last >= 1.0:
                    bar.update(world.time - last)
                    last = world.time
        book = env.rule_book
        assert book is not None
        egos = [v.id for v in scenario.egos]
        laps_target = scenario.episode.ego_laps
        laps_done = sum(min(world.states[a].laps, laps_target or world.states[a].laps) for a in egos)
        ends = []
        for a in egos:
            st = world.states[a]
            start = st.departed_at if st.departed_at is not None else world.time
            ends.append(tracer.finish_time.get(a, world.time) - start)
        per_ego = _write(out, env, tracer, book, recorder, meta or {})
        return EpisodeResult(trace=tracer.rows, laps_completed=laps_done, time_cost_s=max(ends),
                             collisions=len(world.collisions), sim_steps=world.session.step_count,
                             compliance=book.compliance(), per_ego=per_ego)
    finally:
        env.close()


def _write(out: Path, env: TPRLParallelEnv, tracer: StepTracer, book, recorder: Recorder,
           meta: dict) -> dict[str, Any]:
    world = env.world
    assert world is not None
    files = EpisodeDir(out)
    if tracer.rows:
        with files.trace.open("w", newline="") as fh:
            cols = list(tracer.rows[0])
            w = csv.writer(fh)
            w.writerow(cols)
            w.writerows([r[c] for c in cols] for r in tracer.rows)
    commands: list[dict[str, Any]] = []
    brakes: list[dict[str, Any]] = []
    plans: list[Any] = []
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
                      "finished_at_s": tracer.finish_time.get(a), "sumo_offnet_steps": st.sumo_offnet_steps,
                      "sumo_wrong_lane_steps": st.sumo_wrong_lane_steps,
                      "driver": drv.stats() if hasattr(drv, "stats") else {"driver": "sumo"}}
    events = {
        "violations": [{"ego": e.ego, "rule": e.rule, "step": e.step, "time": round(e.time, 4)}
                       for e in book.events()],
        "commands": commands,
        "emergency_brakes": brakes,
    }
    files.events.write_text(json.dumps(events, indent=1))
    files.plans.write_text(json.dumps(plans))
    recorder.write(world, meta)
    return per_ego


def evaluate_episode(controller: Controller, scenario: Scenario, out_dir: str | Path,
                     progress: bool = False) -> dict[str, Any]:
    """One episode of `controller` on `scenario` (its seed and laps) into the new episode directory `out_dir`,
    with metrics.json and eval.json. Written atomically: into a temporary sibling, renamed at the end, so an
    interrupted evaluation leaves nothing. Returns the metrics."""
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out}: directory exists and is not empty; choose a new directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        metrics = _evaluate_into(controller, scenario, tmp, progress)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return metrics


def _evaluate_into(ctl: Controller, sc: Scenario, tmp: Path, progress: bool) -> dict[str, Any]:
    rules = [r.name for r in sc.rules]
    cfg = EnvConfig(variant=ctl.variant, observation=ctl.observation, k_nearest=ctl.k_nearest,
                    ego_driver=ctl.ego_driver, rule_robustness=True)
    ep = run_episode(sc, cfg, ctl.act, tmp, seed=sc.seed, progress=progress,
                     desc=f"evaluate {ctl.name or ctl.info.get('policy', '')}", meta={"evaluation": ctl.info})
    metrics = compute_metrics(ep.trace, rules, laps_completed=ep.laps_completed, time_cost_s=ep.time_cost_s,
                              collisions=ep.collisions, sim_steps=ep.sim_steps)
    assert tuple(metrics) == METRIC_KEYS
    files = EpisodeDir(tmp)
    files.metrics.write_text(json.dumps(metrics, indent=2))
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
        "sumo_offnet_steps": {a: e["sumo_offnet_steps"] for a, e in ep.per_ego.items()},
        "sumo_wrong_lane_steps": {a: e["sumo_wrong_lane_steps"] for a, e in ep.per_ego.items()},
        "notes": "emergency_brakes counts our planner's brake; with the sumo baseline there is none (0).",
    }
    files.info.write_text(json.dumps(info, indent=2))
    return metrics
