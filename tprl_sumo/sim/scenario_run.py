"""Run a scenario to its end with chosen ego drivers; the library behind `tprl scenario run` and `tprl demo`."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tprl_sumo.layout import RecordingDir
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.recording import Recorder
from tprl_sumo.sim.world import EgoDriver, World

__all__ = ["run_scenario"]


def run_scenario(
    scenario: Scenario,
    make_driver: Callable[[str], EgoDriver] | None = None,
    *,
    duration: float | None = None,
    seed: int | None = None,
    record_dir: str | Path | None = None,
    progress: bool = True,
    driver_name: str = "sumo",
    on_step: Callable[[World], None] | None = None,
) -> dict[str, Any]:
    """Drive the scenario until the episode ends (or `duration` [s] of simulated time); return a summary.

    `make_driver(ego_id)` builds each ego's driver (None: SUMO drives). With `record_dir`, the per-step table,
    SUMO's FCD output and the metadata are written there.
    """
    drivers = {v.id: make_driver(v.id) for v in scenario.egos} if make_driver else None
    fcd = str(RecordingDir(Path(record_dir)).fcd) if record_dir else None
    world = World(scenario, drivers, fcd_file=fcd)
    recorder = Recorder(record_dir) if record_dir else None
    if recorder:
        world.listeners.append(recorder)
    if on_step:
        world.listeners.append(on_step)
    limit = duration if duration is not None else scenario.episode.max_time
    total = limit if limit is not None else None
    wall0 = time.perf_counter()
    try:
        world.reset(seed)
        with tqdm(total=total, unit="sim s", disable=not progress, leave=False,
                  bar_format="{l_bar}{bar}| {n:.0f}/{total_fmt} sim s [{elapsed}<{remaining}]") as bar:
            last = 0.0
            while True:
                world.step()
                now = world.time
                if now - last >= 1.0:
                    bar.update(now - last)
                    last = now
                if (duration is not None and now >= duration - 1e-9) or (duration is None and world.episode_over()):
                    break
                if duration is not None and world.egos_done() and scenario.episode.max_time is None:
                    break
        wall = time.perf_counter() - wall0
        summary = summarize(world, wall, driver_name)
        for vid, drv in (drivers or {}).items():
            if hasattr(drv, "stats"):
                summary["vehicles"][vid]["driver"] = drv.stats()
        if recorder:
            recorder.write(world, {"summary": summary})
        return summary
    finally:
        world.close()


def summarize(world: World, wall_s: float, driver_name: str) -> dict[str, Any]:
    """Laps, mean speed, collisions and teleports of a finished run (JSON-serialisable)."""
    vehicles = {}
    for st in world.states.values():
        driven = (world.time - st.departed_at) if st.departed_at is not None else 0.0
        vehicles[st.id] = {
            "role": st.role,
            "laps": st.laps,
            "distance_m": round(st.progress, 3),
            "mean_speed_mps": round(st.progress / driven, 4) if driven > 0 else 0.0,
            "departed_at_s": st.departed_at,
            "sumo_offnet_steps": st.sumo_offnet_steps,
            "sumo_wrong_lane_steps": st.sumo_wrong_lane_steps,
        }
    return {
        "scenario": world.scenario.name,
        "seed": world.session.seed,
        "ego_driver": driver_name,
        "sim_time_s": round(world.time, 4),
        "sim_steps": world.session.step_count,
        "wall_time_s": round(wall_s, 3),
        "vehicles": vehicles,
        "collisions": len(world.collisions),
        "collision_events": [vars(c) for c in world.collisions],
        "teleports": world.teleports,
        "episode_complete": world.egos_done(),
    }
