"""Scenario authoring: a commented scenario for any net (`tprl scenario new`), the built-in catalogue
(`tprl scenario list`) and a drawing of a scenario (`tprl scenario show`). Loaded on first use."""

from tprl_sumo.lazy import lazy_exports

__all__ = ["new_scenario", "scenario_text", "find_route", "catalogue", "draw_scenario"]

__getattr__ = lazy_exports(__name__, {
    "new_scenario": "new", "scenario_text": "new", "find_route": "routes", "catalogue": "catalogue",
    "draw_scenario": "show",
})
