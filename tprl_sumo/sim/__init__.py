"""The simulated world: SUMO in-process (libsumo, or traci), route geometry and its Frenet frame, the `World`
that steps SUMO with our egos overridden, observations, recordings and a headless scenario runner.

Loaded on first use (libsumo loads with the world).
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["World", "VehicleState", "BumperPose", "RouteGeometry", "route_geometry", "FrenetFrame", "Recorder",
           "read_steps", "run_scenario"]

__getattr__ = lazy_exports(__name__, {
    "World": "world", "VehicleState": "world", "BumperPose": "world",
    "RouteGeometry": "route", "route_geometry": "route", "FrenetFrame": "frenet",
    "Recorder": "recording", "read_steps": "recording", "run_scenario": "scenario_run",
})
