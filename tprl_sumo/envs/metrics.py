"""Test metrics of the paper, computed from a per-step trace (so they can be checked on hand-built traces).

A trace row is one simulation step of one ego with at least: `ego`, `violated_<rule>` (0/1),
`emergency_brake` (0/1, the brake is active), `accepted` (1 accepted command, 0 refused, empty/None none).

- rule_compliance[rule]: fraction of the ego's simulation steps in which the rule holds (not violated); with
  several egos, over all their steps.
- emergency_brakes: activations = rising edges of `emergency_brake`, per ego, summed.
- emergency_brake_rate: activations per completed lap.
- off_road_steps: simulation steps in which an ego's footprint reaches past the road's outer lane borders
  (trace column `off_road`, 0/1), summed over egos.
- time_cost_s, collisions, laps_completed, sim_steps: facts of the run, passed in.
- commands: accepted / refused counts of lane-change commands (stay is not a command).
- rule_robustness[rule]: mean and min of the rule's robustness over the steps that have one (trace column
  `robustness_<rule>`; its unit is the rule's, docs/rules.md "Robustness"); None where there is none (an
  unbounded rule, or a trace without robustness).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = ["METRIC_KEYS", "compute_metrics"]

METRIC_KEYS = ("rule_compliance", "emergency_brakes", "emergency_brake_rate", "time_cost_s", "collisions",
               "off_road_steps", "laps_completed", "sim_steps", "commands", "rule_robustness")


def _flag(v: Any) -> bool:
    if v is None or v == "":
        return False
    if isinstance(v, str):
        return v.strip() not in ("0", "false", "False", "")
    return bool(v)


def compute_metrics(
    trace: Iterable[Mapping[str, Any]],
    rules: Sequence[str],
    *,
    laps_completed: int,
    time_cost_s: float,
    collisions: int,
    sim_steps: int,
) -> dict[str, Any]:
    """The evaluation's metrics.json content (exactly METRIC_KEYS) from a per-step trace."""
    steps = 0
    holds = {r: 0 for r in rules}
    brake_prev: dict[str, bool] = {}
    activations = 0
    accepted = refused = off_road = 0
    rob_sum = {r: 0.0 for r in rules}
    rob_min = {r: math.inf for r in rules}
    rob_n = {r: 0 for r in rules}
    for row in trace:
        steps += 1
        off_road += _flag(row.get("off_road"))
        for r in rules:
            if not _flag(row.get(f"violated_{r}")):
                holds[r] += 1
            value = row.get(f"robustness_{r}")
            if value is not None and value != "":
                x = float(value)
                rob_sum[r] += x
                rob_n[r] += 1
                if x < rob_min[r]:
                    rob_min[r] = x
        ego = str(row.get("ego", ""))
        active = _flag(row.get("emergency_brake"))
        if active and not brake_prev.get(ego, False):
            activations += 1
        brake_prev[ego] = active
        acc = row.get("accepted")
        if acc is not None and acc != "":
            if _flag(acc):
                accepted += 1
            else:
                refused += 1
    compliance = {r: (holds[r] / steps if steps else 0.0) for r in rules}
    return {
        "rule_compliance": compliance,
        "emergency_brakes": activations,
        "emergency_brake_rate": activations / laps_completed if laps_completed > 0 else float(activations),
        "time_cost_s": float(time_cost_s),
        "collisions": int(collisions),
        "off_road_steps": int(off_road),
        "laps_completed": int(laps_completed),
        "sim_steps": int(sim_steps),
        "commands": {"accepted": accepted, "refused": refused},
        "rule_robustness": {
            r: ({"mean": rob_sum[r] / rob_n[r], "min": rob_min[r]} if rob_n[r] else None) for r in rules
        },
    }
