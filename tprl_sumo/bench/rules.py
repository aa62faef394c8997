"""`tprl bench rules`: the cost of the rule machinery per simulation step (labels + LTL monitors).

- `bench_monitors`: the online monitors (`rules.monitor`) alone on random labels: the paper's rules R1, R2 on
  the fast path, forced formula progression, and a liveness rule. No SUMO.
- `bench_rules`: the whole `RuleBook.step` (labels + monitors + reward terms) on a real SUMO run, with the labels
  and the monitors also timed alone, for one ego and with both vehicles as egos; and the two egos with every rule
  of the catalogue (Boolean, and with the robustness preset).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace
from typing import Any

import numpy as np

from tprl_sumo.ltl import KNOWN_ATOMS
from tprl_sumo.rules.monitor import PAPER_RULES, RuleMonitor
from tprl_sumo.scenario import Scenario

__all__ = ["bench_monitors", "bench_rules"]


# ----------------------------------------------------------------------------------------------------- monitors


def _time_loop(monitors: list[RuleMonitor], trace: list[dict[str, bool]]) -> float:
    """Mean wall time [µs] per trace step of stepping all ``monitors``."""
    for m in monitors:
        m.reset()
    steps = [m.step for m in monitors]
    start = time.perf_counter()
    if len(steps) == 1:
        (s0,) = steps
        for labels in trace:
            s0(labels)
    else:
        for labels in trace:
            for s in steps:
                s(labels)
    return (time.perf_counter() - start) / len(trace) * 1e6


def bench_monitors(n_steps: int = 100_000, seed: int = 0) -> dict[str, Any]:
    """Per-step cost [µs] of the paper's rules R1, R2 on random labels (all 9 known atoms, p = 0.5 each).

    ``per_step_us`` is R1 + R2 for one ego on the default (fast) path, including the Python loop; multiply by the
    number of egos for a simulation step. ``progression_per_step_us`` forces the general path on the same rules,
    ``liveness_per_step_us`` times the non-safety rule ``G(lane_change -> F rightmost_lane)``.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    rng = np.random.default_rng(seed)
    names = sorted(KNOWN_ATOMS)
    bits = rng.random((n_steps, len(names))) < 0.5
    trace = [dict(zip(names, map(bool, row))) for row in bits.tolist()]
    liveness = "G(lane_change -> F rightmost_lane)"

    def monitors(fast: bool) -> list[RuleMonitor]:
        return [RuleMonitor(text, name, fast_path=fast) for name, text in PAPER_RULES.items()]

    fast = monitors(True)
    _time_loop(fast, trace[: min(n_steps, 1000)])  # warm-up
    per_rule = {m.name: _time_loop([m], trace) for m in fast}
    both = _time_loop(fast, trace)
    violations = {m.name: m.violations for m in fast}
    slow = monitors(False)
    _time_loop(slow, trace[: min(n_steps, 1000)])
    progression = _time_loop(slow, trace)
    live = [RuleMonitor(liveness, "liveness")]
    _time_loop(live, trace[: min(n_steps, 1000)])
    live_us = _time_loop(live, trace)
    return {
        "n_steps": n_steps,
        "seed": seed,
        "rules": dict(PAPER_RULES),
        "per_step_us": both,
        "per_rule_us": per_rule,
        "progression_per_step_us": progression,
        "liveness_rule": liveness,
        "liveness_per_step_us": live_us,
        "violations": violations,
    }


# ------------------------------------------------------------------------------------------- labels + monitors


def _bench_once(scenario: Scenario, steps: int, warmup: int, seed: int | None) -> dict[str, float]:
    """One timed run on a fresh episode; returns mean µs per step of the book, the labelers, the monitors."""
    from tprl_sumo.rules.labels import Labeler
    from tprl_sumo.rules.reward import RuleBook
    from tprl_sumo.sim.world import World

    book = RuleBook.from_scenario(scenario)
    robust = book.robust
    # a second set of monitors, stepped on the same labels, times the monitors alone
    shadow = {
        e: tuple(
            RuleMonitor(r.formula, r.name, r.weight, step_length=scenario.step_length, robust=robust)
            for r in scenario.rules
        )
        for e in book.egos
    }
    labelers = {e: Labeler(e, scenario.labels, net_file=str(scenario.net_file), robust=robust) for e in book.egos}
    world = World(scenario)
    try:
        world.reset(seed)
        book.reset()
        while not all(world.states[e].present for e in book.egos) or not all(
            s.present for s in world.states.values()
        ):
            world.step()
            book.step(world)
        for _ in range(warmup):
            world.step()
            book.step(world)
            for lb in labelers.values():
                lb.compute(world)
        t_book = t_lab = t_mon = 0.0
        true_counts = dict.fromkeys(sorted(KNOWN_ATOMS), 0)
        labelled = 0
        pc = time.perf_counter
        for _ in range(steps):
            world.step()
            t0 = pc()
            out = book.step(world)
            t1 = pc()
            for lb in labelers.values():
                lb.compute(world)
            t2 = pc()
            for e, r in out.items():
                rob = labelers[e].robustness if robust else None
                for m in shadow[e]:
                    m.step(r.labels, rob)
            t3 = pc()
            t_book += t1 - t0
            t_lab += t2 - t1
            t_mon += t3 - t2
            for r in out.values():
                labelled += 1
                for a, v in r.labels.items():
                    true_counts[a] += v
        book.finish()
        return {
            "per_step_us": t_book / steps * 1e6,
            "labels_us": t_lab / steps * 1e6,
            "monitors_us": t_mon / steps * 1e6,
            "violations": book.violations(),
            "label_true_fraction": {a: round(c / max(labelled, 1), 4) for a, c in true_counts.items()},
        }
    finally:
        world.close()


def bench_rules(
    scenario: Scenario | str | None = None, steps: int = 5000, repeats: int = 5, warmup: int = 200,
    seed: int | None = None, two_egos: bool = True, catalogue: bool = True,
) -> dict[str, Any]:
    """Cost of the rule machinery per simulation step [µs] on a real SUMO run (SUMO stepping not timed).

    Runs the scenario (default ``oval_train``: 2 vehicles, 1 ego, rules R1 + R2) with its default drivers,
    waits until every vehicle has departed, warms up, then times ``steps`` steps; medians over ``repeats``
    episodes. ``per_step_us`` is the whole `RuleBook.step` (labels + monitors + reward terms for every ego);
    ``labels_us`` / ``monitors_us`` time the labels alone and the monitors alone on the same states. With
    ``two_egos``, the same is measured with the target turned into a second ego (``two_egos_*`` keys), the
    multi-agent case: 2 vehicles, both labelled. With ``catalogue``, the same two egos are measured with every
    rule of the rule catalogue (``catalogue_*`` keys: Boolean verdicts, preset ``paper``) and with the
    ``robustness`` preset (``catalogue_robust_*``: label and rule robustness every step as well).
    """
    from tprl_sumo import scenario as scenario_mod

    if scenario is None:
        scenario = "oval_train"
    sc = scenario_mod.load(scenario) if isinstance(scenario, str) else scenario
    if steps < 1 or repeats < 1 or warmup < 0:
        raise ValueError(f"steps and repeats must be >= 1, warmup >= 0 (got {steps}, {repeats}, {warmup})")
    if not sc.egos:
        raise ValueError(f"scenario {sc.name!r} has no ego to label")

    def measure(s: Scenario) -> dict[str, Any]:
        runs = [_bench_once(s, steps, warmup, seed) for _ in range(repeats)]
        return {
            "per_step_us": round(statistics.median(r["per_step_us"] for r in runs), 3),
            "labels_us": round(statistics.median(r["labels_us"] for r in runs), 3),
            "monitors_us": round(statistics.median(r["monitors_us"] for r in runs), 3),
            "runs_per_step_us": [round(r["per_step_us"], 3) for r in runs],
            "violations": runs[-1]["violations"],
            "label_true_fraction": runs[-1]["label_true_fraction"],
        }

    res = measure(sc)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "steps": steps,
        "repeats": repeats,
        "warmup": warmup,
        "vehicles": len(sc.vehicles),
        "egos": [v.id for v in sc.egos],
        "rules": {r.name: r.formula for r in sc.rules},
        **res,
        "target_per_step_us": 50.0,
    }
    if two_egos and len(sc.vehicles) >= 2 and len(sc.targets) >= 1:
        both = replace(sc, vehicles=tuple(replace(v, role="ego") for v in sc.vehicles))
        res2 = measure(both)
        out.update({f"two_egos_{k}": v for k, v in res2.items()})
        out["two_egos"] = [v.id for v in both.vehicles]
        if catalogue:
            from tprl_sumo.catalogue import catalogue as rule_catalogue
            from tprl_sumo.scenario import RewardSpec, RuleSpec

            rules = tuple(
                RuleSpec(name=rid, formula=r.formula_text(), scale=r.scale, use=rid)
                for rid, r in rule_catalogue().items()
            )
            every = replace(both, rules=rules, reward=RewardSpec())
            out["catalogue_rules"] = {r.name: r.formula for r in rules}
            out.update({f"catalogue_{k}": v for k, v in measure(every).items()})
            robust = replace(every, reward=RewardSpec(preset="robustness"))
            out.update({f"catalogue_robust_{k}": v for k, v in measure(robust).items()})
    return out
