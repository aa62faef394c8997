"""`tprl scenario list`: the built-in scenarios and nets, with what an author needs to pick one."""

from __future__ import annotations

from typing import Any

from tprl_sumo import nets
from tprl_sumo import scenario as scenario_mod

__all__ = ["catalogue"]


def catalogue() -> dict[str, list[dict[str, Any]]]:
    """{"scenarios": [...], "nets": [...]}: per scenario its net, vehicles, laps and description; per net its
    edges, lanes, lane widths [m], speed limit [m/s] and named routes."""
    import sumolib

    scenarios = []
    for name in scenario_mod.builtin_names():
        sc = scenario_mod.load(name)
        scenarios.append({"name": name, "net": sc.net, "targets": len(sc.targets), "egos": len(sc.egos),
                          "ego_laps": sc.episode.ego_laps, "randomize": sc.randomize.active,
                          "description": sc.description})
    net_rows = []
    for name in nets.builtin_names():
        net = sumolib.net.readNet(str(nets.net_path(name)))
        lanes = [ln for e in net.getEdges() for ln in e.getLanes()]
        net_rows.append({"name": name, "edges": len(net.getEdges()),
                         "lanes_per_edge": sorted({e.getLaneNumber() for e in net.getEdges()}),
                         "lane_width_m": sorted({round(ln.getWidth(), 4) for ln in lanes}),
                         "speed_limit_mps": sorted({round(ln.getSpeed(), 4) for ln in lanes}),
                         "routes": sorted(nets.named_routes(name)), "path": str(nets.net_path(name))})
    return {"scenarios": scenarios, "nets": net_rows}
