"""One soak episode's scenario, drawn from the scenario's `[randomize]` ranges and (soak seed, episode index).

The draw depends on nothing else (not on the number of workers, the order episodes run in or how many ran
before), so a failing episode can be drawn again from its two numbers. Per vehicle, in file order: the depart
time shift, the speed factor, the depart lane; first, the number of targets kept. A draw that makes two
vehicles depart on top of each other (the check `tprl scenario check` makes) is drawn again from the next
attempt number, up to `MAX_ATTEMPTS`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from tprl_sumo.errors import UserError
from tprl_sumo.scenario import Scenario, VehicleSpec, departure_problems

__all__ = ["episode_seed", "draw_episode", "MAX_ATTEMPTS"]

MAX_ATTEMPTS = 100


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode `index` of a soak seeded `seed`, in [0, 2^31): the scenario seed of that episode
    (SUMO's and the env's RNGs), the same for every run of the soak."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0]) & 0x7FFFFFFF


def _draw(sc: Scenario, rng: np.random.Generator) -> tuple[list[VehicleSpec], dict[str, Any]]:
    spec = sc.randomize
    vehicles = list(sc.vehicles)
    record: dict[str, Any] = {}
    if spec.targets is not None:
        keep = int(rng.integers(spec.targets[0], spec.targets[1] + 1))
        kept_targets = {v.id for v in sc.targets[:keep]}
        vehicles = [v for v in vehicles if v.is_ego or v.id in kept_targets]
        record["targets"] = keep
    drawn: dict[str, dict[str, Any]] = {}
    out = []
    for v in vehicles:
        changes: dict[str, Any] = {}
        if spec.depart_time is not None:
            changes["depart_time"] = max(0.0, v.depart_time + float(rng.uniform(*spec.depart_time)))
        if spec.speed_factor is not None:
            f = float(rng.uniform(*spec.speed_factor))
            changes["desired_speed"] = v.desired_speed * f
            changes["depart_speed"] = v.depart_speed * f
        if spec.lanes is not None:
            changes["lane"] = int(rng.choice(spec.lanes))
        out.append(replace(v, **changes))
        drawn[v.id] = {k: round(x, 6) if isinstance(x, float) else x for k, x in changes.items()}
    record["vehicles"] = drawn
    return out, record


def draw_episode(sc: Scenario, seed: int, index: int) -> tuple[Scenario, dict[str, Any]]:
    """(the scenario of episode `index`, what was drawn) for a soak seeded `seed`.

    The returned scenario carries `episode_seed(seed, index)` as its seed; without `[randomize]` ranges it is
    `sc` with that seed. Raises `UserError` when `MAX_ATTEMPTS` draws all depart vehicles on top of each other
    (ranges too wide for the scenario's spacing).
    """
    ep_seed = episode_seed(seed, index)
    if not sc.randomize.active:
        return replace(sc, seed=ep_seed), {"attempt": 0, "vehicles": {}}
    last: list[tuple[str, str]] = []
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), attempt]))
        vehicles, record = _draw(sc, rng)
        last = departure_problems(vehicles)
        if not last:
            record["attempt"] = attempt
            return replace(sc, seed=ep_seed, vehicles=tuple(vehicles)), record
    raise UserError(f"{sc.name}: randomize: {MAX_ATTEMPTS} draws of episode {index} (seed {seed}) all depart "
                    f"vehicles on top of each other, e.g. {last[0][1]}; narrow the ranges or space the vehicles")
