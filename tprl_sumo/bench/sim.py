"""`tprl bench sim`: bare SUMO steps/s (the ceiling) and the World's own cost per step on top of it."""

from __future__ import annotations

import math
import statistics
import time
from typing import Any

from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.session import TRACI_ERRORS
from tprl_sumo.sim.world import SumoDriver, World

__all__ = ["bare_sumo_steps_per_s", "bench_sim"]

#: a looping vehicle's bare-run route covers its desired speed x this over the run (SUMO's own drivers can go a
#: little faster; the check after the run catches a vehicle that still reached its route's end)
_SPEED_MARGIN = 2.0


def bare_sumo_steps_per_s(world: World, steps: int) -> float:
    """SUMO's own steps/s on `world`'s scenario from where it stands (every vehicle departed): `steps` calls of
    `simulationStep`, no Python in between, SUMO driving every vehicle.

    A looping vehicle's SUMO route is a short window of the edges ahead that the World slides along the lap
    (`World._read`); with no World in the loop the window is never slid, the vehicles leave the net at its end
    within seconds and SUMO steps an empty network. So first each looping vehicle gets a route of the laps it
    can drive in `steps` steps, and the egos get SUMO's own control back (their drivers had it off). Checked:
    every looping vehicle is still on the net at the end, else the figure would not be the scenario's. (Before
    this, from a30d088 on, the bare runs of `bench sim` and `bench env` stepped a net the oval's two vehicles had
    left after ~5,000 of their 20,000 steps: 330k-460k steps/s where SUMO driving them runs ~100k.)"""
    tv = world.traci.vehicle
    n_laps = {}
    for vid, st in world.states.items():
        if st.present and st.spec.loop:
            lap = st.geometry.frame.length
            n_laps[vid] = math.ceil(steps * world.step_length * st.spec.desired_speed * _SPEED_MARGIN / lap) + 1
    failed: list[str] = []
    for _ in range(1000):  # SUMO refuses a new route on some junction-internal lanes: try again a step later
        failed = []
        for vid, laps in n_laps.items():
            st = world.states[vid]
            route = st.spec.route
            try:
                tv.setRoute(vid, [route[(st.lap_pos + k) % len(route)] for k in range(len(route) * laps)])
            except TRACI_ERRORS:
                failed.append(vid)
        if not failed:
            break
        world.step()  # (which may slide the windows of those given their laps: all get them again)
    if failed:
        raise RuntimeError(f"bench: could not give {sorted(failed)} a route for the bare SUMO run")
    for vid in world.drivers:
        if world.states[vid].present:
            SumoDriver().attach(world, vid)  # SUMO drives the egos too
    step = world.session.step
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    rate = steps / (time.perf_counter() - t0)
    left = set(n_laps) - set(tv.getIDList())  # (a vehicle with a one-way trip may arrive, as in any run)
    if left:
        raise RuntimeError(f"bench: looping vehicles {sorted(left)} left the net during the bare SUMO run ({steps} "
                           "steps): the figure would be of another scenario")
    return rate


def bench_sim(scenario: Scenario, steps: int = 20000, repeats: int = 5) -> dict[str, Any]:
    """Bare SUMO steps/s (no Python work per step) and World steps/s (state reading, Frenet, collisions).

    Both on the given scenario, after every vehicle has departed; medians over `repeats` runs of `steps` steps.
    """
    world = World(scenario)
    bare, full = [], []
    try:
        for _ in range(repeats):
            world.reset_until_departed()
            bare.append(bare_sumo_steps_per_s(world, steps))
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
