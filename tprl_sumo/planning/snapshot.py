"""Capture one planned lane change in a real scenario and draw it (`tprl plot plan`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import Command
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.plot import plot_plan
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.world import World

__all__ = ["plot_scenario_plan"]


def plot_scenario_plan(scenario: Scenario, out_png: str | Path, at: float = 20.0, direction: str = "left",
                       ego: str | None = None) -> dict[str, Any]:
    """Run `scenario` with the planner driver, command a lane change at `at` [s], track it, draw it.

    The PNG shows the road, the plan, the other vehicles' predicted footprints and the path the MPC drove.
    Returns what happened (accepted or the refusal reason, planning time, tracking error).
    """
    if direction not in ("left", "right"):
        raise UserError(f"--direction: must be left or right (got {direction!r})")
    vid = ego or scenario.egos[0].id
    if vid not in {v.id for v in scenario.egos}:
        raise UserError(f"--ego: {vid!r} is not an ego of scenario {scenario.name!r}")
    drv = PlannerDriver()
    with World(scenario, {vid: drv}) as world:
        world.reset()
        while world.time < at - 1e-9 or not world.states[vid].present:
            world.step()
            if world.episode_over():
                raise UserError(f"--at {at}: the episode ended before the ego could be commanded")
        others = drv._others()
        obstacles = drv._predictions(others, world.time)
        res = drv.command(Command.LEFT if direction == "left" else Command.RIGHT)
        plan = drv.last_plan
        tracked = []
        err = []
        if res.accepted and drv.trajectory is not None:
            traj = drv.trajectory
            while drv.executing and not world.episode_over():
                world.step()
                x, y = drv.state[0], drv.state[1]
                tracked.append((x, y))
                ref = traj.sample(world.time)
                err.append(float(np.hypot(x - ref[0], y - ref[1])))
    if plan is None:
        raise UserError(f"the command was refused before planning: {res.reason}")
    out = plot_plan(plan, drv.corridor, obstacles, out_png, tracked_xy=np.asarray(tracked) if tracked else None,
                    params=drv.params)
    return {
        "png": str(out),
        "accepted": res.accepted,
        "reason": res.reason,
        "plan_ms": round(plan.plan_ms, 3),
        "expansions": plan.expansions,
        "tracking_error_max_m": round(max(err), 4) if err else None,
        "tracking_error_rms_m": round(float(np.sqrt(np.mean(np.square(err)))), 4) if err else None,
    }
