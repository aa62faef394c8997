"""`tprl scenario new`: a commented scenario for a net, sized to its lanes, that `tprl scenario check` accepts.

Sizes scale with the net's lane width: the paper's model cars (0.5 x 0.25 m, wheelbase 0.33 m, standstill gap
0.1 m) run on 0.5 m lanes, so a net whose narrowest lane on the route is w metres gets them times k = w / 0.5
(k = 7 on 3.5 m lanes: 3.5 x 1.75 m cars, as `tprl nets build --scale 7`). Speeds follow the route's speed
limit v_max as in the paper (limit 1.0 m/s: target 0.278, ego 0.556 m/s). Accelerations scale with k but stop
at passenger-car values (2.6 / 4.5 / 9.0 m/s^2). Label distances scale with k; the labels' decelerations are
the vehicles' own; times (step, decision period, reaction time, headway) do not change.

The text is validated with the scenario loader before anything is written, and written atomically.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from tprl_sumo import nets
from tprl_sumo import scenario as scenario_mod
from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.authoring.routes import FoundRoute, find_route
from tprl_sumo.errors import ScenarioError, UserError
from tprl_sumo.scenario import VCLASS

__all__ = ["new_scenario", "scenario_text", "MODEL_LANE_WIDTH"]

MODEL_LANE_WIDTH = 0.5  # [m] the paper's lanes, for which the VehicleSpec / LabelParams defaults are made
_CAR_LIMITS = {"max_accel": 2.6, "max_decel": 4.5, "emergency_decel": 9.0}  # [m/s^2] passenger-car values
TARGET_HEADWAY = 4.0  # [s] between the departures of consecutive targets
EGO_DELAY = 8.0  # [s] the paper's head start of the target before the ego


def _num(v: float) -> str:
    s = f"{v:.4f}".rstrip("0").rstrip(".")
    return s if "." in s or "e" in s else s + ".0"


class _Toml:
    """Lines `key = value   # comment`, comments aligned."""

    def __init__(self) -> None:
        self.lines: list[str | tuple[str, str]] = []

    def raw(self, text: str) -> None:
        self.lines.append(text)

    def kv(self, key: str, value: Any, comment: str) -> None:
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, float):
            text = _num(value)
        elif isinstance(value, str):
            text = '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
        elif isinstance(value, (list, tuple)):
            text = "[" + ", ".join(_num(x) if isinstance(x, float) else
                                   (f'"{x}"' if isinstance(x, str) else str(x)) for x in value) + "]"
        else:
            text = str(value)
        self.lines.append((f"{key} = {text}", comment))

    def render(self) -> str:
        width = max((len(x[0]) for x in self.lines if isinstance(x, tuple) and len(x[0]) <= 60), default=20)
        out = []
        for x in self.lines:
            if isinstance(x, tuple):
                out.append(f"{x[0]:<{width}}  # {x[1]}" if x[1] else x[0])
            else:
                out.append(x)
        return "\n".join(out) + "\n"


def _read_net(net: str, base: Path) -> tuple[str, Path, Any]:
    """(the `net` value to write, the .net.xml path, the sumolib net) of `--net`."""
    import sumolib

    if net in nets.builtin_names():
        path = nets.net_path(net)
        value = net
    else:
        path = Path(net).expanduser().resolve()
        if not net.endswith(".net.xml"):
            raise UserError(f"--net: must be a built-in net ({', '.join(nets.builtin_names())}) or a .net.xml "
                            f"file (got {net!r})")
        if not path.is_file():
            raise UserError(f"--net {net}: file not found")
        try:
            value = os.path.relpath(path, base)
        except ValueError:  # another drive (Windows)
            value = str(path)
    try:
        return value, path, sumolib.net.readNet(str(path), withInternal=True)
    except Exception as exc:  # sumolib raises assorted XML errors
        raise UserError(f"--net {net}: cannot read it as a SUMO net: {exc}") from None


def scenario_text(net: str, out: Path, egos: int = 1, targets: int = 1) -> str:
    """The commented TOML of a new scenario on `net` (a built-in name or a .net.xml path) to be written at `out`.

    Raises `ScenarioError` (`OUT: field: message`) when the net has no drivable route or the result would not
    validate, `UserError` for a missing or unreadable net.
    """
    if egos < 1 or targets < 0:
        raise UserError(f"--egos must be >= 1 and --targets >= 0 (got {egos}, {targets})")
    out = Path(out)
    net_value, net_path, sumo_net = _read_net(net, out.resolve().parent)
    route = find_route(sumo_net)
    if route is None:
        raise ScenarioError(str(out), [("net", f"{net_path}: no edge with a lane open to vClass {VCLASS!r}")])
    lanes = [ln for e in route.edges for ln in sumo_net.getEdge(e).getLanes() if ln.allows(VCLASS)]
    lane_w = min(ln.getWidth() for ln in lanes)
    v_max = min(ln.getSpeed() for ln in lanes)
    first = sumo_net.getEdge(route.edges[0])
    depart_lanes = [ln.getIndex() for ln in first.getLanes() if ln.allows(VCLASS)]
    text = _render(net_value, net_path, route, lane_w, v_max, depart_lanes, egos, targets, out)
    scenario_mod.loads(text, path=str(out), base_dir=out.resolve().parent)  # ScenarioError: nothing written
    return text


def _render(net_value: str, net_path: Path, route: FoundRoute, lane_w: float, v_max: float,
            depart_lanes: list[int], egos: int, targets: int, out: Path) -> str:
    k = lane_w / MODEL_LANE_WIDTH
    v_target = round(0.278 * v_max, 4)
    v_ego = round(0.556 * v_max, 4)
    dyn = {key: round(min(base * k, _CAR_LIMITS[key]), 4)
           for key, base in (("max_accel", 0.5), ("max_decel", 1.0), ("emergency_decel", 2.0))}
    length, width = round(0.5 * k, 4), round(0.25 * k, 4)
    t = _Toml()
    t.raw(f"# A scenario made by `tprl scenario new` on {net_path.name}: {targets} SUMO target(s) ahead, "
          f"{egos} ego(s) behind,")
    t.raw(f"# on the route found in the net ({'a loop' if route.loop else 'a trip: the net has no loop'} of "
          f"{len(route.edges)} edges, {route.length:.1f} m; narrowest lane {lane_w:g} m, speed limit "
          f"{v_max:g} m/s).")
    t.raw(f"# Sizes are the paper's model cars x {k:g} (lane width / 0.5 m). Format: docs/scenarios.md.")
    t.kv("name", out.stem, "default: the file name")
    t.kv("description", f"{targets} target(s) and {egos} ego(s) on {net_path.name}", "free text")
    t.kv("net", net_value, "built-in net or a .net.xml path (relative to this file)")
    t.kv("step_length", 0.02, "[s] simulation step")
    t.kv("seed", 0, "SUMO --seed and every RNG of a run")
    t.kv("decision_period", 300, "N [sim steps]: how long a high-level command is held (6 s)")
    t.raw("")
    t.raw("[routes]")
    t.kv("main", list(route.edges), "found in the net: " + ("the last edge leads to the first" if route.loop
                                                            else "the longest drivable trip"))
    t.raw("")
    t_depart = [TARGET_HEADWAY * j for j in range(targets)]
    e_depart = [(t_depart[-1] if targets else -EGO_DELAY) + EGO_DELAY * (i + 1) for i in range(egos)]
    last = max(t_depart + e_depart)
    t.raw("[episode]")
    if route.loop:
        laps = 3
        t.kv("ego_laps", laps, "ends when every ego has driven this many laps")
        t.kv("max_time", float(math.ceil(last + 2.0 * laps * route.length / v_target)),
             "[s] safety stop: the laps at half the target's speed")
    else:
        t.kv("max_time", float(math.ceil(last + 1.5 * route.length / v_target)),
             "[s] the trip at 2/3 of the target's speed")
    for j in range(targets):
        t.raw("")
        t.raw("[[vehicles]]")
        t.kv("id", f"target_{j}", "unique vehicle id")
        t.kv("role", "target", "SUMO drives it")
        _vehicle(t, route, t_depart[j], depart_lanes[j % len(depart_lanes)], v_target, length, width, k, dyn,
                 speed_rule="0.278 x the route's speed limit")
    for i in range(egos):
        t.raw("")
        t.raw("[[vehicles]]")
        t.kv("id", "ego" if egos == 1 else f"ego_{i}", "unique vehicle id; one agent per ego")
        t.kv("role", "ego", "our driver: planner + MPC + emergency brake, a policy picks lane changes")
        _vehicle(t, route, e_depart[i], depart_lanes[0], v_ego, length, width, k, dyn,
                 speed_rule="0.556 x the route's speed limit")
    t.raw("")
    t.raw("[[rules]]")
    t.kv("name", "R1", "rule name (reported per rule)")
    t.kv("formula", "G(!dense -> rightmost_lane)", "keep right unless traffic is dense")
    t.raw("")
    t.raw("[[rules]]")
    t.kv("name", "R2", "rule name")
    t.kv("formula", "G(lane_change -> sd_front)", "change lanes only at a safe distance to the vehicle in front")
    t.raw("")
    t.raw("[labels]                # the atomic propositions' parameters (docs/rules.md); distances x k")
    t.kv("dense_radius", round(1.5 * k, 4), "[m] vehicles this close (centre to centre) are near")
    t.kv("dense_count", 1, "dense when at least this many are near")
    t.kv("reaction_time", 0.3, "[s] safe distance: the follower drives on this long before braking")
    t.kv("ego_decel", dyn["max_decel"], "[m/s^2] safe distance: the follower's braking (the cars' max_decel)")
    t.kv("other_decel", dyn["emergency_decel"], "[m/s^2] safe distance: the leader's braking (emergency_decel)")
    t.kv("min_safe_gap", round(0.1 * k, 4), "[m] added to every safe distance")
    t.kv("relation_range", round(5.0 * k, 4), "[m] route distance of in_front / behind / left / right / sd_*")
    t.kv("lane_end_threshold", round(1.0 * k, 4), "[m] a right lane ending within this counts as none")
    t.raw("")
    t.raw("[reward]")
    t.kv("preset", "paper", "rules only; `progress` adds a reward per metre driven")
    t.raw("")
    t.raw("[randomize]             # drawn per episode by `tprl soak` and training with env.randomize")
    t.kv("depart_time", [-1.0, 2.0], "[s] added to each vehicle's depart_time (floored at 0)")
    t.kv("speed_factor", [0.8, 1.2], "[-] factor on each vehicle's desired and depart speed")
    t.kv("lanes", depart_lanes, "each vehicle's depart lane is drawn from these")
    if targets:
        t.kv("targets", [min(1, targets), targets], "[min, max] targets kept (the first ones of this file)")
    return t.render()


def _vehicle(t: _Toml, route: FoundRoute, depart: float, lane: int, speed: float, length: float, width: float,
             k: float, dyn: dict[str, float], speed_rule: str) -> None:
    t.kv("route", "main", "a named route or a list of edge ids")
    t.kv("loop", route.loop, "drive the route again and again" if route.loop else "one trip")
    t.kv("depart_time", float(depart), "[s]")
    t.kv("depart_speed", speed, "[m/s], <= desired_speed")
    t.kv("desired_speed", speed, f"[m/s] cruise speed: {speed_rule}")
    t.kv("lane", lane, "depart lane, 0 = rightmost")
    t.kv("depart_pos", 0.0, "[m] front bumper along the first edge")
    t.kv("length", length, "[m] 0.5 x k")
    t.kv("width", width, "[m] 0.25 x k, <= the lane width")
    t.kv("wheelbase", round(0.33 * k, 4), "[m] 0.33 x k, < length")
    t.kv("min_gap", round(0.1 * k, 4), "[m] SUMO standstill gap, 0.1 x k")
    t.kv("max_steer", 0.5, "[rad]")
    t.kv("max_steer_rate", 1.5, "[rad/s]")
    t.kv("max_accel", dyn["max_accel"], "[m/s^2]")
    t.kv("max_decel", dyn["max_decel"], "[m/s^2] comfortable braking")
    t.kv("emergency_decel", dyn["emergency_decel"], "[m/s^2] full braking")
    t.kv("tau", 1.0, "[s] SUMO car-following headway")


def new_scenario(net: str, out: str | Path, egos: int = 1, targets: int = 1, force: bool = False) -> Path:
    """Write a new scenario for `net` to `out` (refusing an existing file unless `force`); returns its path."""
    path = Path(out)
    if path.suffix != ".toml":
        raise UserError(f"--out {path}: must be a .toml file")
    if path.exists() and not force:
        raise UserError(f"--out {path}: file exists; choose a new name (or --force)")
    text = scenario_text(net, path, egos=egos, targets=targets)
    atomic_write_text(path, text)
    return path
