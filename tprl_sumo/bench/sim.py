"""`tprl bench sim`: bare SUMO steps/s (the ceiling) and the World's own cost per step on top of it."""

from __future__ import annotations

import statistics
import time
from typing import Any

from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.world import World

__all__ = ["bench_sim"]


def bench_sim(scenario: Scenario, steps: int = 20000, repeats: int = 5) -> dict[str, Any]:
    """Bare SUMO steps/s (no Python work per step) and World steps/s (state reading, Frenet, collisions).

    Both on the given scenario, after every vehicle has departed; medians over `repeats` runs of `steps` steps.
    """
    world = World(scenario)
    bare, full = [], []
    try:
        for _ in range(repeats):
            world.reset_until_departed()
            t0 = time.perf_counter()
            for _ in range(steps):
                world.session.step()
            bare.append(steps / (time.perf_counter() - t0))
            world.reset_until_departed()
            t0 = time.perf_counter()
            for _ in range(steps):
                world.step()
            full.append(steps / (time.perf_counter() - t0))
    finally:
        world.close()
    b, f = statistics.median(bare), statistics.median(full)
    return {
        "scenario": scenario.name,
        "steps": steps,
        "repeats": repeats,
        "bare_sumo_steps_per_s": round(b, 1),
        "world_steps_per_s": round(f, 1),
        "world_overhead_us_per_step": round((1 / f - 1 / b) * 1e6, 2),
        "bare_runs": [round(x, 1) for x in bare],
        "world_runs": [round(x, 1) for x in full],
    }
