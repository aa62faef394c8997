"""Benchmarks of the ego driver on the real maps: `tprl bench env` (full stack vs bare SUMO)."""

from __future__ import annotations

import statistics
import time
from typing import Any

from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.world import World

__all__ = ["bench_env"]


class _Timed:
    """Wraps a callable and accumulates its wall time [s]."""

    def __init__(self, fn) -> None:
        self.fn, self.total = fn, 0.0

    def __call__(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.total += time.perf_counter() - t0


def bench_env(scenario: Scenario, steps: int = 20000, repeats: int = 3) -> dict[str, Any]:
    """Full stack (rule policy + hybrid A* + MPC + emergency brake + SUMO) steps/s vs bare SUMO, same run.

    Each repeat: bare SUMO steps (no Python per step) from a fresh reload, then the full stack from another
    reload, both starting once every vehicle has departed. Also splits the full-stack time into SUMO's own
    step, the driver (of which planning and MPC) and the rest (World: moveToXY, state reading, Frenet,
    collision checks).
    """
    egos = [v.id for v in scenario.egos]
    full, bare, parts = [], [], []
    world = World(scenario, {vid: PlannerDriver(policy=RulePolicy()) for vid in egos})
    try:
        for _ in range(repeats):
            world.reset_until_departed()
            t0 = time.perf_counter()
            for _ in range(steps):
                world.session.step()
            bare.append(steps / (time.perf_counter() - t0))

            drivers = {vid: PlannerDriver(policy=RulePolicy()) for vid in egos}
            world.drivers.update(drivers)
            world.reset_until_departed()
            sumo_step = _Timed(world.session.traci.simulationStep)
            world.session.traci.simulationStep = sumo_step  # type: ignore[assignment]
            ctl = {vid: _Timed(d.control) for vid, d in drivers.items()}
            for vid, d in drivers.items():
                d.control = ctl[vid]  # type: ignore[method-assign]
            n_plans0 = {vid: len(d.plan_ms) for vid, d in drivers.items()}
            try:
                t0 = time.perf_counter()
                for _ in range(steps):
                    world.step()
                wall = time.perf_counter() - t0
            finally:
                world.session.traci.simulationStep = sumo_step.fn  # type: ignore[assignment]
            full.append(steps / wall)
            plan_s = sum(sum(d.plan_ms[n_plans0[v]:]) for v, d in drivers.items()) / 1e3
            mpc_n = sum(len(d.mpc_ms) for d in drivers.values())
            mpc_s = sum(sum(d.mpc_ms) for d in drivers.values()) / 1e3
            driver_s = sum(c.total for c in ctl.values())
            parts.append({
                "sumo_step_us": sumo_step.total / steps * 1e6,
                "driver_us": driver_s / steps * 1e6,
                "planner_us": plan_s / steps * 1e6,
                "mpc_us": mpc_s / steps * 1e6,
                "mpc_solves": mpc_n,
                "world_rest_us": (wall - sumo_step.total - driver_s) / steps * 1e6,
                "lane_changes": sum(d.lane_changes_completed for d in drivers.values()),
                "collisions": len(world.collisions),
            })
    finally:
        world.close()
    f, b = statistics.median(full), statistics.median(bare)
    med = {k: round(statistics.median(p[k] for p in parts), 2) for k in parts[0]}
    return {
        "scenario": scenario.name,
        "steps": steps,
        "repeats": repeats,
        "sim_steps_per_s": round(f, 1),
        "bare_sumo_steps_per_s": round(b, 1),
        "ratio": round(f / b, 4),
        "per_step_us": round(1e6 / f, 2),
        "breakdown_us_per_step": med,
        "full_runs": [round(x, 1) for x in full],
        "bare_runs": [round(x, 1) for x in bare],
    }
