"""Scenario model: what a TOML scenario file says, loaded and validated in one pass.

A scenario names a net (built-in or a `.net.xml` path), the simulation step, the seed, when an episode ends,
the decision period N of Time-Period RL, the vehicles (SUMO-driven `target`s and `ego`s driven by our planner),
the traffic rules (LTL text), the label parameters and the reward preset. The format is documented in
`docs/scenarios.md`. Every problem found is reported at once as `FILE: field: message (got value)`.
"""

from __future__ import annotations

import math
import operator
import sys
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from tprl_sumo import nets
from tprl_sumo.catalogue import CatalogueError, catalogue_rule
from tprl_sumo.data import SCENARIOS_DIR
from tprl_sumo.errors import ScenarioError
from tprl_sumo.ltl import KNOWN_ATOMS, FormulaError, monitorability_problem, parse

__all__ = [
    "Scenario",
    "VehicleSpec",
    "EpisodeEnd",
    "RuleSpec",
    "LabelParams",
    "RewardSpec",
    "RandomizeSpec",
    "VCLASS",
    "load",
    "loads",
    "dumps",
    "departure_problems",
    "resolve_path",
    "builtin_names",
    "SCENARIOS_DIR",
    "TRAIN_SCENARIO",
    "TEST_SCENARIO",
    "REWARD_PRESETS",
]

#: the paper's maps: train on the oval, test on the crossroad (built-in scenario names)
TRAIN_SCENARIO = "oval_train"
TEST_SCENARIO = "crossroad_test"
ROLES = ("target", "ego")
REWARD_PRESETS = ("paper", "progress", "robustness")
#: SUMO's vehicle class of every scenario vehicle: the route file sets none, so SUMO's default (passenger)
#: decides which lanes a vehicle may use and which connections it may drive
VCLASS = "passenger"


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle: who drives it, its size and dynamics, where and when it departs."""

    id: str
    role: str = "target"
    route: tuple[str, ...] = ()  # edge ids of ONE lap (for loop=True) or of the whole trip
    route_name: str | None = None  # the named route it came from, if any
    loop: bool = True  # drive the route again and again (closed routes only)
    depart_time: float = 0.0  # [s]
    depart_speed: float = 0.0  # [m/s]
    desired_speed: float = 0.278  # [m/s]
    lane: int = 0  # depart lane index, 0 = rightmost
    depart_pos: float = 0.0  # [m] along the first edge (front bumper)
    length: float = 0.5  # [m]
    width: float = 0.25  # [m]
    wheelbase: float = 0.33  # [m]
    min_gap: float = 0.1  # [m] SUMO standstill gap
    max_steer: float = 0.5  # [rad]
    max_steer_rate: float = 1.5  # [rad/s]
    max_accel: float = 0.5  # [m/s^2]
    max_decel: float = 1.0  # [m/s^2] comfortable braking
    emergency_decel: float = 2.0  # [m/s^2] full braking
    tau: float = 1.0  # [s] SUMO car-following headway (targets, and the ego under the `sumo` driver)
    sumo_lane_changes: bool = False  # may SUMO change lanes for this vehicle (targets / `sumo` ego driver)
    color: str = ""  # SUMO colour "r,g,b" (empty: by role)

    @property
    def is_ego(self) -> bool:
        return self.role == "ego"


@dataclass(frozen=True)
class EpisodeEnd:
    """An episode ends when every ego has driven `ego_laps` laps, or at `max_time`, whichever comes first."""

    ego_laps: int | None = 5
    max_time: float | None = None  # [s] simulated


@dataclass(frozen=True)
class RuleSpec:
    """A traffic rule: LTL text over the label atoms, weighted in the reward.

    ``scale``: the robustness [the rule's unit] that earns the full weight in the ``robustness`` preset;
    ``use``: the catalogue id it came from (its parameters filled into ``formula``), empty for a written rule.
    """

    name: str
    formula: str
    weight: float = 1.0
    scale: float = 1.0
    use: str = ""


@dataclass(frozen=True)
class LabelParams:
    """Parameters of the atomic propositions (definitions, formulas and a worked example: docs/rules.md)."""

    dense_radius: float = 1.5  # [m] r_dense: Euclidean centre-to-centre distance within which a vehicle is "near"
    dense_count: int = 1  # dense when at least this many other vehicles are within dense_radius
    reaction_time: float = 0.3  # [s] safe distance: the following vehicle drives on this long before braking
    ego_decel: float = 1.0  # [m/s^2] safe distance: braking of the FOLLOWING vehicle of a pair (the ego for
    #                         sd_front, the vehicle behind for sd_rear); conservative = gentle
    other_decel: float = 2.0  # [m/s^2] safe distance: braking of the LEADING vehicle (the vehicle ahead for
    #                           sd_front, the ego for sd_rear); its worst case = hard
    min_safe_gap: float = 0.1  # [m] added to every safe distance (so it is never below this)
    relation_range: float = 5.0  # [m] route distance (centre to centre) of in_front / behind / left / right / sd_*
    lane_end_threshold: float = 1.0  # [m] a right lane closed to the car within this distance ahead counts as none
    speed_limit: float = 0.6  # [m/s] speed_limit_ok: the ego's speed is at most this (the nets' lanes allow 1.0)
    brake_threshold: float = 0.5  # [m/s^2] braking_hard: the ego decelerates at least this hard
    pass_range: float = 1.0  # [m] faster_than_left: route distance (centre to centre) of a vehicle being passed
    pass_speed_margin: float = 0.05  # [m/s] faster_than_left: the ego is faster than it by more than this

    #: what a parameter absent from the scenario file follows (tprl_sumo.scaling): the defaults above are the
    #: model-car values; ego_decel / other_decel come from the vehicles themselves (`label_defaults`)
    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {
        "dense_radius": "travel", "min_safe_gap": "body", "relation_range": "travel", "lane_end_threshold": "travel",
        "speed_limit": "speed", "pass_range": "travel", "pass_speed_margin": "speed",
    }
    #: (brake_threshold follows the ego's max_decel: half of it, as on the model car)
    UNSCALED: ClassVar[tuple[str, ...]] = ("dense_count", "reaction_time", "ego_decel", "other_decel",
                                           "brake_threshold")


@dataclass(frozen=True)
class RewardSpec:
    """Reward preset: `paper` = rules only; `progress` adds a progress term (why: docs/rules.md, "Rewards");
    `robustness` = per rule weight x the rule's robustness / scale clipped to [-1, 1], plus an optional progress
    term.

    Scenario files default `progress_weight` to 1.0 with preset `progress`, 0 with `robustness`; `paper` requires 0.
    """

    preset: str = "paper"
    progress_weight: float = 0.0  # reward per metre of route progress (`progress`, and `robustness` if > 0)


@dataclass(frozen=True)
class RandomizeSpec:
    """Ranges a soak (`tprl soak`) or a training with `env.randomize` draws each episode from, so that many
    episodes cover many situations.

    Unset ranges are not drawn; a scenario without a `[randomize]` table runs unchanged everywhere (evaluation
    never reads this table). Drawn per vehicle, in file order, from (soak seed, episode index).
    """

    depart_time: tuple[float, float] | None = None  # [s] shift added to each vehicle's depart_time (floored at 0)
    speed_factor: tuple[float, float] | None = None  # [-] factor on each vehicle's desired and depart speed
    lanes: tuple[int, ...] | None = None  # depart lane of each vehicle, drawn from these indices
    targets: tuple[int, int] | None = None  # [min, max] targets kept (the first ones of the file, in order)

    @property
    def active(self) -> bool:
        """True when at least one range is set."""
        return any(v is not None for v in (self.depart_time, self.speed_factor, self.lanes, self.targets))


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Paths are absolute; routes are resolved to edge lists."""

    name: str
    path: Path | None
    net: str  # built-in name or the path given
    net_file: Path
    step_length: float  # [s]
    seed: int
    episode: EpisodeEnd
    decision_period: int  # N [sim steps]
    vehicles: tuple[VehicleSpec, ...]
    rules: tuple[RuleSpec, ...] = ()
    labels: LabelParams = field(default_factory=LabelParams)
    reward: RewardSpec = field(default_factory=RewardSpec)
    routes: dict[str, tuple[str, ...]] = field(default_factory=dict)
    description: str = ""
    sumo_args: tuple[str, ...] = ()
    randomize: RandomizeSpec = field(default_factory=RandomizeSpec)

    @property
    def egos(self) -> tuple[VehicleSpec, ...]:
        return tuple(v for v in self.vehicles if v.is_ego)

    @property
    def targets(self) -> tuple[VehicleSpec, ...]:
        return tuple(v for v in self.vehicles if not v.is_ego)

    def vehicle(self, vid: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(f"no vehicle {vid!r} in scenario {self.name!r}; vehicles: {[v.id for v in self.vehicles]}")

    def with_overrides(self, **changes: Any) -> Scenario:
        """A copy with top-level fields replaced (e.g. seed=3, episode=EpisodeEnd(...))."""
        return replace(self, **changes)


# ----------------------------------------------------------------------------------------------- validation
_MISSING = object()


class _Checker:
    """Collects problems instead of stopping at the first one."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.problems: list[tuple[str, str]] = []

    def err(self, where: str, msg: str) -> None:
        self.problems.append((where, msg))

    def take(self, table: dict, key: str, where: str, kind: str, default: Any = _MISSING, **rng: Any) -> Any:
        """Pop `key` from `table`, check its type and range; on a problem record it and return the default."""
        if key not in table:
            if default is _MISSING:
                self.err(f"{where}{key}", f"missing (expected {kind})")
                return None
            return default
        value = table.pop(key)
        ok, value = _coerce(value, kind)
        if not ok:
            self.err(f"{where}{key}", f"must be {kind} (got {value!r})")
            return None if default is _MISSING else default
        for op, bound in rng.items():
            good = {"gt": operator.gt, "ge": operator.ge, "lt": operator.lt, "le": operator.le}[op](value, bound)
            if not good:
                sym = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}[op]
                self.err(f"{where}{key}", f"must be {sym} {bound} (got {value!r})")
                return None if default is _MISSING else default
        return value

    def unknown(self, table: dict, where: str, allowed: list[str]) -> None:
        for key in table:
            self.err(f"{where}{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _coerce(value: Any, kind: str) -> tuple[bool, Any]:
    if kind == "a number":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False, value
        return True, float(value)
    if kind == "an integer":
        if isinstance(value, bool) or not isinstance(value, int):
            return False, value
        return True, value
    if kind == "a boolean":
        return isinstance(value, bool), value
    if kind == "a string":
        return isinstance(value, str), value
    if kind == "a table":
        return isinstance(value, dict), value
    if kind == "a list":
        return isinstance(value, list), value
    if kind == "a string or a list of edge ids":
        ok = isinstance(value, str) or (isinstance(value, list) and all(isinstance(x, str) for x in value))
        return ok, value
    raise AssertionError(kind)


_VEHICLE_NUMBERS = {
    # name: (kind, range) ; defaults come from VehicleSpec
    "depart_time": ("a number", {"ge": 0.0}),
    "depart_speed": ("a number", {"ge": 0.0}),
    "desired_speed": ("a number", {"gt": 0.0}),
    "depart_pos": ("a number", {"ge": 0.0}),
    "length": ("a number", {"gt": 0.0}),
    "width": ("a number", {"gt": 0.0}),
    "wheelbase": ("a number", {"gt": 0.0}),
    "min_gap": ("a number", {"ge": 0.0}),
    "max_steer": ("a number", {"gt": 0.0, "lt": 1.5}),
    "max_steer_rate": ("a number", {"gt": 0.0}),
    "max_accel": ("a number", {"gt": 0.0}),
    "max_decel": ("a number", {"gt": 0.0}),
    "emergency_decel": ("a number", {"gt": 0.0}),
    "tau": ("a number", {"gt": 0.0}),
}
_LABEL_FIELDS = {f.name: f for f in fields(LabelParams)}
_VEHICLE_DEFAULTS = {f.name: f.default for f in fields(VehicleSpec)}


@lru_cache(maxsize=16)
def _read_net(net_file: str):
    import sumolib

    return sumolib.net.readNet(net_file, withInternal=True)


def _resolve_net(ck: _Checker, raw: Any, base: Path) -> tuple[str, Path | None]:
    if raw is None:
        return "", None
    builtin = nets.builtin_names()
    if raw in builtin:
        return raw, nets.net_path(raw)
    p = Path(raw).expanduser()
    if not p.is_absolute():
        p = (base / p).resolve()
    if not raw.endswith(".net.xml"):
        ck.err("net", f"must be a built-in net ({', '.join(builtin)}) or a path to a .net.xml file (got {raw!r})")
        return raw, None
    if not p.is_file():
        ck.err("net", f"file not found: {p} (got {raw!r})")
        return raw, None
    return raw, p


def _check_route(ck: _Checker, where: str, edges: list[str], net, loop: bool) -> bool:
    """Every edge a normal edge of the net with a lane open to `VCLASS`, and each edge leading to the next (and
    the last to the first for a loop) through a connection between lanes open to it."""
    ok = True
    for k, e in enumerate(edges):
        if not net.hasEdge(e):
            ck.err(f"{where}[{k}]", f"edge {e!r} is not in the net")
            ok = False
        elif net.getEdge(e).getFunction() == "internal":
            ck.err(f"{where}[{k}]", f"edge {e!r} is a junction-internal edge; list normal edges only")
            ok = False
        elif not any(ln.allows(VCLASS) for ln in net.getEdge(e).getLanes()):
            allowed = sorted({c for ln in net.getEdge(e).getLanes() for c in ln.getPermissions()})
            ck.err(f"{where}[{k}]", f"edge {e!r} has no lane open to vClass {VCLASS!r} (SUMO's class of scenario "
                                    f"vehicles); its lanes allow: {', '.join(allowed) or 'nothing'}")
            ok = False
    if not ok:
        return False
    pairs = list(zip(edges, edges[1:]))
    if loop:
        pairs.append((edges[-1], edges[0]))
    for k, (a, b) in enumerate(pairs):
        conns = net.getEdge(a).getOutgoing().get(net.getEdge(b), [])
        what = "the last edge does not lead back to the first (loop = true)" if loop and k == len(edges) - 1 else (
            "route is disconnected"
        )
        if not conns:
            ck.err(where, f"{what}: no connection {a!r} -> {b!r}")
            ok = False
        elif not any(c.getFromLane().allows(VCLASS) and c.getToLane().allows(VCLASS) for c in conns):
            ck.err(where, f"{what} for vClass {VCLASS!r}: the connections {a!r} -> {b!r} join lanes closed to it")
            ok = False
    return ok


def _usable_lanes(net, edges: list[str]) -> list:
    """The lanes of the route's edges open to `VCLASS` (the lanes its vehicle may drive in)."""
    return [ln for e in edges for ln in net.getEdge(e).getLanes() if ln.allows(VCLASS)]


def _check_widths(ck: _Checker, net, vehicles: list[tuple[int, VehicleSpec]]) -> None:
    """A vehicle must fit its lanes: one problem for the net when its lanes are all narrower than every vehicle
    (a net at another scale), else one per vehicle wider than a lane of its route."""
    if not vehicles:
        return
    lanes = [ln for e in net.getEdges() if e.getFunction() != "internal" for ln in e.getLanes() if ln.allows(VCLASS)]
    if not lanes:
        ck.err("net", f"no lane of the net is open to vClass {VCLASS!r} (SUMO's class of scenario vehicles)")
        return
    widest = max(ln.getWidth() for ln in lanes)
    narrowest_vehicle = min(v.width for _, v in vehicles)
    if widest < narrowest_vehicle:
        ck.err("net", f"its lanes are narrower than every vehicle: widest lane {widest:g} m, narrowest vehicle "
                      f"{narrowest_vehicle:g} m (a net at another scale? `tprl nets build --scale K` builds the "
                      f"built-in nets at another size)")
        return
    for i, v in vehicles:
        tight = [ln for ln in _usable_lanes(net, list(v.route)) if ln.getWidth() < v.width]
        if tight:
            ln = min(tight, key=lambda x: x.getWidth())
            ck.err(f"vehicles[{i}].width", f"wider than lane {ln.getID()!r} of its route ({ln.getWidth():g} m; "
                                           f"{len(tight)} lane(s) of the route are narrower) (got {v.width:g})")


def loads(text: str, path: str | Path = "<string>", base_dir: Path | None = None) -> Scenario:
    """Parse and validate scenario TOML text. Raises `ScenarioError` listing every problem."""
    shown = str(path)
    base = base_dir if base_dir is not None else (Path(path).resolve().parent if path != "<string>" else Path.cwd())
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(shown, [("", f"not valid TOML: {exc}")]) from None
    ck = _Checker(shown)

    name = ck.take(raw, "name", "", "a string", default=Path(shown).stem)
    description = ck.take(raw, "description", "", "a string", default="")
    net_raw = ck.take(raw, "net", "", "a string")
    step_length = ck.take(raw, "step_length", "", "a number", default=0.02, gt=0.0, le=1.0)
    seed = ck.take(raw, "seed", "", "an integer", default=0, ge=0, lt=2**31)
    period = ck.take(raw, "decision_period", "", "an integer", default=300, ge=1)
    net_name, net_file = _resolve_net(ck, net_raw, base)

    sumo_args: tuple[str, ...] = ()
    sumo_tbl = ck.take(raw, "sumo", "", "a table", default={})
    if sumo_tbl:
        sumo_tbl = dict(sumo_tbl)
        extra = ck.take(sumo_tbl, "extra_args", "sumo.", "a list", default=[])
        if extra is not None:
            if not all(isinstance(a, str) for a in extra):
                ck.err("sumo.extra_args", f"must be a list of strings (got {extra!r})")
            else:
                sumo_args = tuple(extra)
        ck.unknown(sumo_tbl, "sumo.", ["extra_args"])

    # episode
    ep = ck.take(raw, "episode", "", "a table", default={})
    ep = dict(ep or {})
    ego_laps = ck.take(ep, "ego_laps", "episode.", "an integer", default=None, ge=1)
    max_time = ck.take(ep, "max_time", "episode.", "a number", default=None, gt=0.0)
    ck.unknown(ep, "episode.", ["ego_laps", "max_time"])
    if ego_laps is None and max_time is None:
        ck.err("episode", "needs ego_laps and/or max_time (got neither)")
    episode = EpisodeEnd(ego_laps=ego_laps, max_time=max_time)

    net = None
    if net_file is not None:
        try:
            net = _read_net(str(net_file))
        except Exception as exc:  # sumolib raises assorted XML errors
            ck.err("net", f"cannot read {net_file}: {exc}")

    # named routes: the built-in net's, then the scenario's own [routes]
    routes: dict[str, tuple[str, ...]] = {}
    if net_name in nets.builtin_names():
        routes.update({k: tuple(v) for k, v in nets.named_routes(net_name).items()})
    rt = ck.take(raw, "routes", "", "a table", default={})
    for rname, redges in dict(rt or {}).items():
        if not (isinstance(redges, list) and redges and all(isinstance(e, str) for e in redges)):
            ck.err(f"routes.{rname}", f"must be a non-empty list of edge ids (got {redges!r})")
            continue
        routes[rname] = tuple(redges)

    # vehicles
    vehicles: list[VehicleSpec] = []
    routed: list[tuple[int, VehicleSpec]] = []  # vehicles whose route is drivable (index in the file)
    vlist = ck.take(raw, "vehicles", "", "a list")
    if vlist is not None and not vlist:
        ck.err("vehicles", "needs at least one vehicle (got an empty list)")
    seen: set[str] = set()
    for i, vt in enumerate(vlist or []):
        where = f"vehicles[{i}]."
        if not isinstance(vt, dict):
            ck.err(f"vehicles[{i}]", f"must be a table (got {vt!r})")
            continue
        vt = dict(vt)
        vid = ck.take(vt, "id", where, "a string")
        if vid is not None:
            if not vid or any(c.isspace() for c in vid):
                ck.err(f"{where}id", f"must be a non-empty id without spaces (got {vid!r})")
            elif vid in seen:
                ck.err(f"{where}id", f"duplicate vehicle id (got {vid!r})")
            seen.add(vid)
        role = ck.take(vt, "role", where, "a string", default="target")
        if role is not None and role not in ROLES:
            ck.err(f"{where}role", f"must be one of {', '.join(ROLES)} (got {role!r})")
        loop = ck.take(vt, "loop", where, "a boolean", default=True)
        lane = ck.take(vt, "lane", where, "an integer", default=0, ge=0)
        sumo_lc = ck.take(vt, "sumo_lane_changes", where, "a boolean", default=role == "ego")
        color = ck.take(vt, "color", where, "a string", default="")
        nums = {}
        for key, (kind, rng) in _VEHICLE_NUMBERS.items():
            nums[key] = ck.take(vt, key, where, kind, default=_VEHICLE_DEFAULTS[key], **rng)
        route_raw = ck.take(vt, "route", where, "a string or a list of edge ids")
        route_name = None
        edges: list[str] = []
        if isinstance(route_raw, str):
            route_name = route_raw
            if route_raw not in routes:
                ck.err(f"{where}route",
                       f"unknown named route (known: {', '.join(sorted(routes)) or 'none'}) (got {route_raw!r})")
            else:
                edges = list(routes[route_raw])
        elif isinstance(route_raw, list):
            if not route_raw:
                ck.err(f"{where}route", "must not be empty (got [])")
            edges = list(route_raw)
        ck.unknown(vt, where, ["id", "role", "route", "loop", "lane", "sumo_lane_changes", "color", *_VEHICLE_NUMBERS])
        route_ok = False
        if net is not None and edges and loop is not None:
            route_ok = _check_route(ck, f"{where}route", edges, net, bool(loop))
            if route_ok:
                first = net.getEdge(edges[0])
                if lane is not None and lane >= first.getLaneNumber():
                    ck.err(f"{where}lane", f"edge {edges[0]!r} has lanes 0..{first.getLaneNumber() - 1} (got {lane})")
                elif lane is not None and not first.getLane(lane).allows(VCLASS):
                    ck.err(f"{where}lane", f"lane {lane} of edge {edges[0]!r} is closed to vClass {VCLASS!r} "
                                           f"(got {lane})")
                if nums["depart_pos"] is not None and nums["depart_pos"] > first.getLength():
                    ck.err(
                        f"{where}depart_pos",
                        f"must be <= the length of edge {edges[0]!r} ({first.getLength():.3f} m) "
                        f"(got {nums['depart_pos']})",
                    )
        if nums["depart_speed"] is not None and nums["desired_speed"] is not None and (
            nums["depart_speed"] > nums["desired_speed"] + 1e-9
        ):
            ck.err(f"{where}depart_speed",
                   f"must be <= desired_speed {nums['desired_speed']} (got {nums['depart_speed']})")
        if nums["wheelbase"] is not None and nums["length"] is not None and nums["wheelbase"] >= nums["length"]:
            ck.err(f"{where}wheelbase", f"must be < length {nums['length']} (got {nums['wheelbase']})")
        if None in (vid, role, loop, lane, sumo_lc, color) or None in nums.values() or not edges:
            continue
        vehicles.append(
            VehicleSpec(
                id=vid, role=role, route=tuple(edges), route_name=route_name, loop=loop, lane=lane,
                sumo_lane_changes=sumo_lc, color=color, **nums,
            )
        )
        if route_ok:
            routed.append((i, vehicles[-1]))
    if net is not None:
        _check_widths(ck, net, routed)
    if vlist and all(isinstance(v, dict) for v in vlist) and len(vehicles) == len(vlist):
        if not any(v.is_ego for v in vehicles):
            ck.err("vehicles", "needs at least one vehicle with role = 'ego'")
        _check_departures(ck, vehicles)
    randomize = _parse_randomize(ck, ck.take(raw, "randomize", "", "a table", default={}), vehicles,
                                 [v for _, v in routed], net)

    # rules
    rules: list[RuleSpec] = []
    rlist = ck.take(raw, "rules", "", "a list", default=[])
    rule_names: set[str] = set()
    for i, rtab in enumerate(rlist or []):
        where = f"rules[{i}]."
        if not isinstance(rtab, dict):
            ck.err(f"rules[{i}]", f"must be a table (got {rtab!r})")
            continue
        rtab = dict(rtab)
        use = ck.take(rtab, "use", where, "a string", default=None)
        entry = None
        if use is not None:
            try:
                entry = catalogue_rule(use)
            except CatalogueError as exc:
                ck.err(f"{where}{exc.field}", exc.message)
        rname = ck.take(rtab, "name", where, "a string", default=use if use is not None else _MISSING)
        if use is None:
            formula = ck.take(rtab, "formula", where, "a string")
        elif "formula" in rtab:
            ck.err(f"{where}formula", f"a rule that uses catalogue rule {use!r} takes its formula (override params)")
            rtab.pop("formula")
            formula = None
        else:
            formula = None
        params = ck.take(rtab, "params", where, "a table", default={}) if use is not None else {}
        weight = ck.take(rtab, "weight", where, "a number", default=1.0, ge=0.0)
        scale = ck.take(rtab, "scale", where, "a number", default=entry.scale if entry else 1.0, gt=0.0)
        ck.unknown(rtab, where, ["use", "name", "formula", "params", "weight", "scale"] if use is not None
                   else ["use", "name", "formula", "weight", "scale"])
        if entry is not None and params is not None:
            try:
                formula = entry.formula_text(params)
                entry.formula(params)
            except CatalogueError as exc:
                ck.err(f"{where}{exc.field}", exc.message)
                formula = None
        if rname is not None:
            if rname in rule_names:
                ck.err(f"{where}name", f"duplicate rule name (got {rname!r})")
            rule_names.add(rname)
        if formula is not None:
            msg = _formula_problem(formula)
            if msg:
                ck.err(f"{where}{'params' if use is not None else 'formula'}", msg)
        if None not in (rname, formula, weight, scale):
            rules.append(RuleSpec(name=rname, formula=formula, weight=weight, scale=scale, use=use or ""))

    # labels: what the file leaves out follows the egos' size, speed and braking and the net's lanes
    defaults = label_defaults(vehicles, net)
    labels = defaults
    lt = ck.take(raw, "labels", "", "a table", default={})
    if lt:
        lt = dict(lt)
        vals = {}
        for key, f in _LABEL_FIELDS.items():
            kind = "an integer" if f.type in ("int", int) else "a number"
            rng = ({"ge": 1} if kind == "an integer"
                   else {"ge": 0.0} if key in ("reaction_time", "min_safe_gap", "pass_speed_margin") else {"gt": 0.0})
            vals[key] = ck.take(lt, key, "labels.", kind, default=getattr(defaults, key), **rng)
        ck.unknown(lt, "labels.", list(_LABEL_FIELDS))
        if None not in vals.values():
            labels = LabelParams(**vals)

    # reward
    reward = RewardSpec()
    rw = ck.take(raw, "reward", "", "a table", default={})
    if rw:
        rw = dict(rw)
        preset = ck.take(rw, "preset", "reward.", "a string", default="paper")
        if preset is not None and preset not in REWARD_PRESETS:
            ck.err("reward.preset", f"must be one of {', '.join(REWARD_PRESETS)} (got {preset!r})")
        default_w = 1.0 if preset == "progress" else 0.0
        pw = ck.take(rw, "progress_weight", "reward.", "a number", default=default_w, ge=0.0)
        ck.unknown(rw, "reward.", ["preset", "progress_weight"])
        if preset in REWARD_PRESETS and pw is not None:
            if preset == "paper" and pw != 0.0:
                ck.err("reward.progress_weight", f"must be 0 with preset 'paper' (got {pw})")
            # preset 'robustness' may add a progress term too (progress_weight, default 0)
            reward = RewardSpec(preset=preset, progress_weight=pw)

    ck.unknown(
        raw, "",
        ["name", "description", "net", "step_length", "seed", "decision_period", "episode", "vehicles", "rules",
         "labels", "reward", "routes", "sumo", "randomize"],
    )
    if ck.problems:
        raise ScenarioError(shown, ck.problems)
    assert net_file is not None  # a missing or bad net is one of the problems above
    return Scenario(
        name=name, path=Path(path).resolve() if path != "<string>" else None, net=net_name, net_file=net_file,
        step_length=step_length, seed=seed, episode=episode, decision_period=period, vehicles=tuple(vehicles),
        rules=tuple(rules), labels=labels, reward=reward, routes=routes, description=description,
        sumo_args=sumo_args, randomize=randomize,
    )


def route_lane_width(net: Any, route: tuple[str, ...]) -> float | None:
    """Mean lane width of a route's edges [m] (None without a net or edges), as `sim.route` measures it."""
    if net is None or not route:
        return None
    widths = [ln.getWidth() for e in route if net.hasEdge(e) for ln in net.getEdge(e).getLanes()]
    return float(sum(widths) / len(widths)) if widths else None


def label_defaults(vehicles: list[VehicleSpec] | tuple[VehicleSpec, ...], net: Any = None) -> LabelParams:
    """The label parameters of a scenario that sets none: the model-car values scaled to its first ego (or first
    vehicle) and its lanes (`LabelParams.SCALING`), the safe-distance decelerations from the vehicles: the
    ego's comfortable `max_decel` for the follower, the hardest `emergency_decel` of the others for the leader.
    On the model-car maps these are exactly the `LabelParams` defaults."""
    from tprl_sumo.scaling import Scale, scaled

    base = LabelParams()
    if not vehicles:
        return base
    egos = [v for v in vehicles if v.is_ego]
    ref = egos[0] if egos else vehicles[0]
    others = [v for v in vehicles if v is not ref]
    width = route_lane_width(net, ref.route) or 0.5
    out = scaled(base, Scale.of(ref.length, width, ref.desired_speed if ref.desired_speed > 0 else 0.556))
    return replace(out, ego_decel=ref.max_decel, brake_threshold=0.5 * ref.max_decel,
                   other_decel=max((v.emergency_decel for v in others), default=ref.emergency_decel))


def _range(ck: _Checker, tbl: dict, key: str, kind: str, **bounds: Any) -> tuple | None:
    """`[randomize]` KEY = [lo, hi]: two numbers (or integers) with lo <= hi, each within `bounds`."""
    where = f"randomize.{key}"
    if key not in tbl:
        return None
    value = tbl.pop(key)
    pair = [_coerce(x, kind) for x in value] if isinstance(value, list) else []
    if len(pair) != 2 or not all(ok for ok, _ in pair):
        ck.err(where, f"must be [lo, hi], two {'integers' if kind == 'an integer' else 'numbers'} (got {value!r})")
        return None
    lo, hi = pair[0][1], pair[1][1]
    for op, bound in bounds.items():
        good = {"gt": operator.gt, "ge": operator.ge}[op]
        if not (good(lo, bound) and good(hi, bound)):
            ck.err(where, f"both ends must be {'>' if op == 'gt' else '>='} {bound} (got {value!r})")
            return None
    if lo > hi:
        ck.err(where, f"lo must be <= hi (got {value!r})")
        return None
    return (lo, hi)


def _parse_randomize(ck: _Checker, tbl: Any, vehicles: list[VehicleSpec], routed: list[VehicleSpec],
                     net) -> RandomizeSpec:
    """The `[randomize]` table: ranges checked against the vehicles (`routed`: those with a drivable route, whose
    first edge the lanes are checked on) and the net (docs/scenarios.md)."""
    if not tbl:
        return RandomizeSpec()
    tbl = dict(tbl)
    depart = _range(ck, tbl, "depart_time", "a number")
    speed = _range(ck, tbl, "speed_factor", "a number", gt=0.0)
    targets = _range(ck, tbl, "targets", "an integer", ge=0)
    lanes: tuple[int, ...] | None = None
    if "lanes" in tbl:
        raw = tbl.pop("lanes")
        if not (isinstance(raw, list) and raw and all(_coerce(x, "an integer")[0] and x >= 0 for x in raw)):
            ck.err("randomize.lanes", f"must be a non-empty list of lane indices >= 0 (got {raw!r})")
        else:
            lanes = tuple(sorted(set(raw)))
            if net is not None:
                for v in routed:
                    first = net.getEdge(v.route[0])
                    bad = [k for k in lanes if k >= first.getLaneNumber() or not first.getLane(k).allows(VCLASS)]
                    if bad:
                        ck.err("randomize.lanes", f"lane(s) {bad} are not lanes of edge {v.route[0]!r} open to "
                                                  f"vClass {VCLASS!r}, where vehicle {v.id!r} departs (got {raw!r})")
                        lanes = None
                        break
    n_targets = sum(1 for v in vehicles if not v.is_ego)
    if targets is not None and targets[1] > n_targets:
        ck.err("randomize.targets", f"at most the {n_targets} target(s) the file declares (got {list(targets)!r})")
        targets = None
    ck.unknown(tbl, "randomize.", ["depart_time", "speed_factor", "lanes", "targets"])
    return RandomizeSpec(depart_time=depart, speed_factor=speed, lanes=lanes, targets=targets)


def _formula_problem(text: str) -> str | None:
    """Parse an LTL rule with the formula language (`tprl_sumo.ltl`); the error text names the column.

    A formula that parses but that the online monitor cannot take (a past-time or bounded operator under an
    unbounded one) is a problem too.
    """
    try:
        formula = parse(text, known_atoms=KNOWN_ATOMS)
    except FormulaError as exc:
        return f"{exc} (got {text!r})"
    problem = monitorability_problem(formula)
    return None if problem is None else f"{problem} (got {text!r})"


def _check_departures(ck: _Checker, vehicles: list[VehicleSpec]) -> None:
    """Reject vehicles that would depart overlapping another one (same lane, bumpers closer than a length)."""
    for i, a in enumerate(vehicles):
        for j in range(i + 1, len(vehicles)):
            b = vehicles[j]
            if a.route[0] != b.route[0] or a.lane != b.lane:
                continue
            first, second = (a, b) if a.depart_time <= b.depart_time else (b, a)
            # where the earlier one is when the later one departs (constant speed: a lower bound on its travel)
            moved = first.depart_speed * (second.depart_time - first.depart_time)
            gap = abs(first.depart_pos + moved - second.depart_pos)
            need = max(first.length, second.length) + max(first.min_gap, second.min_gap)
            if gap < need:
                k = vehicles.index(second)
                ck.err(
                    f"vehicles[{k}].depart_pos",
                    f"departs on top of {first.id!r}: bumper gap {gap:.3f} m at t={second.depart_time:g} s "
                    f"is less than length + min_gap = {need:.3f} m (got {second.depart_pos})",
                )


def departure_problems(vehicles: list[VehicleSpec]) -> list[tuple[str, str]]:
    """(field, message) of every vehicle departing on top of another one (the check `loads` makes), for
    scenarios built in code (a soak's drawn episodes)."""
    ck = _Checker("")
    _check_departures(ck, vehicles)
    return ck.problems


def dumps(sc: Scenario) -> str:
    """TOML text of a scenario as `loads` reads it back (routes as edge lists, the net as an absolute path for a
    user net): the record of a scenario built in code, e.g. one drawn soak episode."""
    import tomli_w

    def table(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
        out = {}
        for f in fields(obj):
            v = getattr(obj, f.name)
            if f.name in skip or v is None:
                continue
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    doc: dict[str, Any] = {
        "name": sc.name, "description": sc.description,
        "net": sc.net if sc.net in nets.builtin_names() else str(sc.net_file),
        "step_length": sc.step_length, "seed": sc.seed, "decision_period": sc.decision_period,
        "episode": table(sc.episode),
        "vehicles": [table(v, skip=("route_name",)) for v in sc.vehicles],
        "rules": [{k: v for k, v in table(r).items() if k != "use"} for r in sc.rules],  # (formulas filled in)
        "labels": table(sc.labels),
        "reward": table(sc.reward),
    }
    if sc.sumo_args:
        doc["sumo"] = {"extra_args": list(sc.sumo_args)}
    if sc.randomize.active:
        doc["randomize"] = table(sc.randomize)
    return tomli_w.dumps(doc)


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with the package (`oval_train`, `crossroad_test`, ...)."""
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def resolve_path(path: str | Path) -> Path:
    """The file a scenario argument names: an existing path as given; else a built-in scenario by name
    (`oval_train`) or by its checkout path (`scenarios/oval_train.toml`, from any directory). A path that is
    neither is returned unchanged (the loader reports it as not found)."""
    p = Path(path)
    if p.exists():
        return p
    name = p.name[:-5] if p.name.endswith(".toml") else p.name
    builtin = SCENARIOS_DIR / f"{name}.toml"
    by_name = p.suffix == "" and len(p.parts) == 1
    by_checkout_path = not p.is_absolute() and p.parent == Path("scenarios")
    if (by_name or by_checkout_path) and builtin.is_file():
        return builtin
    return p


def load(path: str | Path) -> Scenario:
    """Load and validate a scenario file, or a built-in scenario by name (see `resolve_path`)."""
    p = resolve_path(path)
    if not p.is_file():
        hint = f" (built-in scenarios: {', '.join(builtin_names())})" if Path(path).suffix == "" else ""
        raise ScenarioError(str(path), [("", f"file not found{hint}")])
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), [("", f"cannot read: {exc}")]) from None
    return loads(text, path=str(p), base_dir=p.resolve().parent)
