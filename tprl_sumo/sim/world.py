"""The simulated world: a SUMO session, the scenario's vehicles in route coordinates, pluggable ego drivers.

Each step: every departed ego's driver proposes its next pose (or lets SUMO drive); overridden poses go to SUMO
with `moveToXY` (exact position, on the SUMO lane our own route coordinates name) and `setPreviousSpeed`, so
SUMO traffic reacts to them; SUMO steps; then every vehicle's state is read back and mapped to its route's
Frenet frame (s, d), laps are counted from route progress, and collisions are checked by SUMO and by our own
footprint overlap test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tprl_sumo.geometry import box_corners, front_bumper, sumo_angle
from tprl_sumo.scenario import Scenario, VehicleSpec
from tprl_sumo.sim.route import RouteGeometry, SumoLane, route_geometry
from tprl_sumo.sim.session import ROUTE_WINDOW, TRACI_ERRORS, SumoSession

__all__ = ["World", "VehicleState", "EgoDriver", "SumoDriver", "BumperPose", "CollisionEvent", "boxes_overlap",
           "Track", "place_overridden", "place_driven", "advance_route", "sumo_lane_hint", "vehicle_states",
           "MOVE_EXACT_HINTED"]

#: moveToXY keepRoute: keep the exact position (bit 2) and match freely (no bit 1), so SUMO takes the lane our
#: edge + lane hint names. Route matching (bit 1) only looks at the junction lanes of lane 0's connection and,
#: on a route that passes a junction twice, can pick the other pass: SUMO then had the ego off its network.
MOVE_EXACT_HINTED = 2


@dataclass
class BumperPose:
    """An overridden vehicle pose for the next step: FRONT-BUMPER centre x, y [m] (what SUMO's moveToXY takes),
    heading psi [rad, CCW from +x], speed [m/s]."""

    x: float
    y: float
    psi: float
    speed: float


class EgoDriver(Protocol):
    """Drives one ego. `control` returns the pose for the next step, or None to let SUMO drive."""

    name: str

    def attach(self, world: World, vid: str) -> None:
        """Called once when the vehicle has departed (its state is valid)."""

    def control(self, world: World, vid: str) -> BumperPose | None:
        """The pose the vehicle shall have after the coming step."""


class SumoDriver:
    """SUMO drives the ego with its own car-following and lane-change models (a baseline for authoring)."""

    name = "sumo"

    def attach(self, world: World, vid: str) -> None:
        spec = world.scenario.vehicle(vid)
        world.traci.vehicle.setSpeedMode(vid, 31)  # SUMO's default: all its checks (an ego's driver had them off)
        # 0b011001010101 = SUMO default (1621); 0 = no lane changes at all (the vehicle keeps its lane)
        world.traci.vehicle.setLaneChangeMode(vid, 1621 if spec.sumo_lane_changes else 0)

    def control(self, world: World, vid: str) -> BumperPose | None:
        return None


@dataclass
class VehicleState:
    """One vehicle as seen this step. Positions are the vehicle CENTRE unless named otherwise."""

    id: str
    spec: VehicleSpec
    geometry: RouteGeometry
    present: bool = False  # departed and not yet arrived
    departed_at: float | None = None  # [s]
    x: float = 0.0  # [m] centre
    y: float = 0.0
    psi: float = 0.0  # [rad] heading, CCW from +x
    speed: float = 0.0  # [m/s]
    accel: float = 0.0  # [m/s^2]
    lane_id: str = ""
    route_index: int = 0
    s: float = 0.0  # [m] along the route's reference line (lane 0 centre), in [0, lap) for loops
    d: float = 0.0  # [m] lateral offset from the reference line, + = left
    lane: int = 0  # route lane index containing the centre (0 = rightmost)
    progress: float = 0.0  # [m] route distance driven since departure
    laps: int = 0  # completed laps (loop routes)
    overridden: bool = False
    window_pos: int = -1  # lap_pos at which the route window was last slid
    lap_pos: int = 0  # position of the current edge in the scenario route (one lap for loops)
    # SUMO's view, since departure: steps it had the vehicle off its network (lane ID ''), and overridden steps
    # it had it on another lane than the one our own route position names (its car following and collision
    # check then miss it; both expected 0)
    sumo_offnet_steps: int = 0
    sumo_wrong_lane_steps: int = 0
    # `sim.observation.relative_to`'s last result per other vehicle, with the values it was computed from
    _relative: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def role(self) -> str:
        return self.spec.role

    @property
    def front_xy(self) -> tuple[float, float]:
        """Front-bumper centre [m] (SUMO's position of the vehicle)."""
        return front_bumper(self.x, self.y, self.psi, self.spec.length)


class Track:
    """Per-vehicle constants of the step loop (the vehicle's spec and route geometry do not change in an episode;
    the World and the decision server's FrameWorld keep one per vehicle)."""

    __slots__ = ("h", "radius", "closed", "lap", "half_lap", "lane_width", "n_lanes", "loop", "n_route", "project",
                 "heading_at", "wrap", "sumo_lane_at", "match_range")

    def __init__(self, st: VehicleState) -> None:
        g = st.geometry
        self.h = 0.5 * st.spec.length  # centre -> front bumper [m]
        self.radius = 0.5 * math.hypot(st.spec.length, st.spec.width)  # circumscribed circle [m]
        self.closed = g.closed
        self.lap = g.length
        self.half_lap = 0.5 * g.frame.length
        self.lane_width = g.lane_width
        self.n_lanes = g.n_lanes
        self.loop = st.spec.loop
        self.n_route = len(st.spec.route)
        self.project = g.frame.project_point
        self.heading_at = g.frame.heading_at
        self.wrap = g.frame.wrap
        self.sumo_lane_at = g.sumo_lane_at
        # moveToXY's search radius [m]: SUMO scores every lane of every edge near the point (100 m by default:
        # ~90 us a step on the crossroad, ~20 us with keepRoute=3). An on-road front bumper is within half a lane
        # width of the hinted lane's centre line, but with a radius of one lane width SUMO missed the hinted
        # junction lane now and then (160 steps of a crossroad rule episode); two lane widths: never seen
        self.match_range = 2.0 * g.lane_width


@dataclass(frozen=True)
class CollisionEvent:
    """A collision that started this step, seen by SUMO (`source='sumo'`) or our footprint test (`'footprint'`).

    `source='sumo-unconfirmed'`: SUMO reported a pair with an overridden vehicle whose footprints do not touch
    (kept in `World.unconfirmed`, not in `World.collisions`). SUMO checks such a vehicle where its own lane
    mapping of moveToXY put it during the move phase; with keepRoute=3 (before issue 13) that could be ~0.5 m
    from the pose we set (stuck at the end of a lane whose junction lane route matching could not reach).
    `detail` has SUMO's type, lane and position.
    """

    time: float
    a: str
    b: str
    source: str
    detail: str = ""


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals given as (4, 2) corner arrays."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa = a @ normals.T
        pb = b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def place_overridden(st: VehicleState, c: Track, fx: float, fy: float, psi: float, speed: float,
                     accel: float) -> None:
    """A vehicle whose pose is given (overridden): its centre from the front bumper (fx, fy) [m] along its
    heading psi [rad]; speed [m/s] and accel [m/s^2] as given. Route coordinates follow (`advance_route`)."""
    st.psi = psi
    st.accel = accel
    st.speed = speed
    h = c.h
    st.x = fx - h * math.cos(psi)
    st.y = fy - h * math.sin(psi)


def place_driven(st: VehicleState, c: Track, fx: float, fy: float, s_front_hint: float, speed: float,
                 accel: float) -> tuple[float, float]:
    """A vehicle seen only by its front bumper (fx, fy) [m] (SUMO-driven): located on its route near
    `s_front_hint` [m]; its heading is the route's tangent half a length behind the bumper (the chord's direction)
    and its centre half a length back along it (SUMO's own angle spans front to back along the lanes driven, which
    right after a lane change near a junction points ~35 deg off the road). Returns the centre's (s, d) [m]."""
    h = c.h
    s_front, d = c.project(fx, fy, s_front_hint)
    psi = st.psi = c.heading_at(s_front - h)
    st.speed = speed
    st.accel = accel
    st.x = fx - h * math.cos(psi)
    st.y = fy - h * math.sin(psi)
    return (c.wrap(s_front - h) if c.closed else s_front - h), d


def sumo_lane_hint(st: VehicleState, c: Track, fx: float, fy: float) -> tuple[SumoLane, float, float]:
    """The SUMO lane an overridden vehicle with its front bumper at (fx, fy) [m] is placed on, and the point
    moved onto that lane's range [m] (what moveToXY gets; see `World.step`)."""
    s_front, d_front = c.project(fx, fy, st.s + c.h)
    lane = c.sumo_lane_at(fx, fy, s_front, d_front)
    x, y = lane.inside(fx, fy)
    return lane, x, y


def vehicle_states(sc: Scenario) -> tuple[dict[str, VehicleState], dict[str, Track]]:
    """A fresh VehicleState and its Track per vehicle of `sc` (before departure)."""
    states = {v.id: VehicleState(id=v.id, spec=v, geometry=route_geometry(str(sc.net_file), v.route, v.loop))
              for v in sc.vehicles}
    return states, {vid: Track(st) for vid, st in states.items()}


def advance_route(st: VehicleState, c: Track, s: float, d: float, first: bool) -> None:
    """The vehicle's new route coordinates (s, d) [m]: progress since departure, lane, laps (plain floats: the
    same arithmetic as FrenetFrame.signed_gap and RouteGeometry.lane_index, inlined)."""
    if first:
        st.progress = 0.0
    elif c.closed:
        half = c.half_lap
        st.progress += (s - st.s + half) % c.lap - half  # FrenetFrame.signed_gap
    else:
        st.progress += s - st.s
    st.s, st.d = s, d
    k = math.floor(d / c.lane_width + 0.5)  # RouteGeometry.lane_index
    st.lane = 0 if k < 0 else (c.n_lanes - 1 if k >= c.n_lanes else k)
    if c.closed:
        st.laps = int(math.floor(st.progress / c.lap + 1e-9))


class World:
    """The scenario running in SUMO, with ego drivers.

    Args:
        scenario: validated scenario.
        drivers: ego id -> driver; egos without one are driven by `SumoDriver`.
        session: an existing session to use (else one is created; `fcd_file` / `gui` are passed to it).
    """

    def __init__(
        self,
        scenario: Scenario,
        drivers: dict[str, EgoDriver] | None = None,
        *,
        gui: bool = False,
        fcd_file: str | None = None,
        extra_args: tuple[str, ...] = (),
        backend: str = "libsumo",
    ) -> None:
        self.scenario = scenario
        self.session = SumoSession(scenario, gui=gui, fcd_file=fcd_file, extra_args=extra_args, backend=backend)
        self.drivers: dict[str, EgoDriver] = {}
        for v in scenario.egos:
            self.drivers[v.id] = (drivers or {}).get(v.id) or SumoDriver()
        unknown = set(drivers or {}) - set(self.drivers)
        if unknown:
            raise ValueError(f"drivers given for vehicles that are not egos: {sorted(unknown)}")
        self.states: dict[str, VehicleState] = {}
        self.collisions: list[CollisionEvent] = []
        self.unconfirmed: list[CollisionEvent] = []  # SUMO reports the footprints contradict (see CollisionEvent)
        self.teleports = 0
        self._touching: set[tuple[str, str]] = set()
        self._unconfirmed_pairs: set[tuple[str, str]] = set()  # unconfirmed last step (rising edges only)
        self._unconfirmed_now: set[tuple[str, str]] = set()
        self._pending: dict[str, BumperPose] = {}
        self._hinted: dict[str, SumoLane] = {}  # the SUMO lane an overridden vehicle was placed on this step
        self._tracks: dict[str, Track] = {}
        self._ego_ids: list[str] | None = None  # `egos`, for `_ego_scenario`
        self._ego_scenario: Scenario | None = None
        self.listeners: list = []  # callables(world) after every step (recorders, monitors)

    # ------------------------------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | None = None) -> None:
        """Start (or reload) the scenario at t = 0."""
        if self.session.is_open:
            self.session.reload(seed)
        else:
            self.session.start(seed)
        self.states, self._tracks = vehicle_states(self.scenario)
        self.collisions = []
        self.unconfirmed = []
        self.teleports = 0
        self._touching = set()
        self._unconfirmed_pairs, self._unconfirmed_now = set(), set()
        self._pending = {}
        self._hinted = {}

    def reset_until_departed(self, seed: int | None = None) -> None:
        """`reset`, then step until every vehicle has departed (the state benchmarks start from)."""
        self.reset(seed)
        while not all(s.present for s in self.states.values()):
            self.step()

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------- stepping
    @property
    def traci(self):
        """The backend's TraCI API (the libsumo module or a traci Connection)."""
        return self.session.traci

    @property
    def time(self) -> float:
        return self.session.time

    @property
    def step_length(self) -> float:
        return self.scenario.step_length

    def step(self) -> list[CollisionEvent]:
        """Advance one step; returns the collisions that started in it."""
        tv = self.traci.vehicle
        for vid, driver in self.drivers.items():
            st = self.states[vid]
            if not st.present:
                continue
            pose = driver.control(self, vid)
            st.overridden = pose is not None
            if pose is not None:
                self._pending[vid] = pose
                # our route coordinates of the front bumper (SUMO's reference point) name the SUMO lane: its
                # edge and lane index are moveToXY's hint, so SUMO puts the ego on that lane (junction lanes
                # included) and keeps it on its network. At a joint where two lanes meet at an angle, a bumper
                # on the outside of the bend projects onto neither lane and SUMO would take another lane or none:
                # SUMO then gets the point moved onto the lane's range (by less than a centimetre on the nets
                # here, for a step or two); our own state keeps the pose.
                c = self._tracks[vid]
                lane, x, y = sumo_lane_hint(st, c, pose.x, pose.y)
                self._hinted[vid] = lane
                tv.moveToXY(vid, lane.edge_id, lane.index, x, y, sumo_angle(pose.psi), MOVE_EXACT_HINTED,
                            c.match_range)
                tv.setPreviousSpeed(vid, max(pose.speed, 0.0))
        self.session.step()
        new = self._refresh()
        for fn in self.listeners:
            fn(self)
        return new

    def _refresh(self) -> list[CollisionEvent]:
        tv = self.traci.vehicle
        sim = self.traci.simulation
        now = self.session.time
        for vid in sim.getDepartedIDList():
            if vid in self.states:
                st = self.states[vid]
                st.present = True
                st.departed_at = now
                st.route_index = st.lap_pos = 0
                self._read(st, first=True)
                if vid in self.drivers:
                    self.drivers[vid].attach(self, vid)
                elif not st.spec.sumo_lane_changes:
                    tv.setLaneChangeMode(vid, 0)  # SUMO keeps this target in its lane
        for vid in sim.getArrivedIDList():
            if vid in self.states:
                self.states[vid].present = False
        read = self._read
        for st in self.states.values():
            if st.present and st.departed_at != now:
                read(st, False)
        self.teleports += sim.getStartingTeleportNumber()
        return self._collisions(now)

    def _read(self, st: VehicleState, first: bool) -> None:
        # once per vehicle and step: SUMO's readings here, the arithmetic on them in `place_overridden`,
        # `place_driven` and `advance_route` (shared with the decision server's FrameWorld)
        tv = self.traci.vehicle
        vid = st.id
        c = self._tracks[vid]
        pose = self._pending.pop(vid, None)
        lane_id = st.lane_id = tv.getLaneID(vid)
        if not lane_id:
            st.sumo_offnet_steps += 1
        if pose is not None:  # overridden: heading and speed are ours (SUMO's speed is implied, in lane units)
            # the pose we set (SUMO's may differ by the nudge onto a lane's range, see `step`)
            place_overridden(st, c, pose.x, pose.y, pose.psi, pose.speed,
                             (pose.speed - st.speed) / self.scenario.step_length)
            s_sumo = d_sumo = None
        else:
            fx, fy = tv.getPosition(vid)
            hint = st.s + c.h if not first else st.geometry.edge_hint(st.lap_pos, tv.getLanePosition(vid))
            s_sumo, d_sumo = place_driven(st, c, fx, fy, hint, tv.getSpeed(vid), tv.getAcceleration(vid))
        index = tv.getRouteIndex(vid)
        if pose is not None:
            # overridden: where it is on the route comes from our own s (SUMO's matching sets its route index
            # to the first occurrence of the edge in the route it keeps, which on laps is an earlier one)
            hinted = self._hinted.pop(vid)
            st.lap_pos = hinted.route_pos
            st.route_index = index
            if lane_id != hinted.lane_id:
                st.sumo_wrong_lane_steps += 1
        elif index != st.route_index:
            st.lap_pos = (st.lap_pos + index - st.route_index) % c.n_route if c.loop else index
            st.route_index = index
        if c.loop and st.lap_pos != st.window_pos and lane_id and not lane_id.startswith(":"):
            # a loop's SUMO route is a short window of the edges ahead, slid at every new edge: SUMO's own
            # vehicles follow it, an overridden one needs the edges ahead on it (else SUMO replaces its route
            # by the matched edge alone), and a short route costs SUMO little per step. SUMO keeps the passed
            # edges, so the route index keeps counting.
            try:
                tv.setRoute(vid, self._window(st))
                st.window_pos = st.lap_pos
            except TRACI_ERRORS:
                pass  # on a junction-internal lane this step: slide at the next one
        if s_sumo is not None and d_sumo is not None:
            s, d = s_sumo, d_sumo
        elif first:
            s, d = c.project(st.x, st.y, st.geometry.edge_hint(st.lap_pos, tv.getLanePosition(vid) - c.h))
        else:
            s, d = c.project(st.x, st.y, st.s)
        advance_route(st, c, s, d, first)

    def _collisions(self, now: float) -> list[CollisionEvent]:
        new: list[CollisionEvent] = []
        touching: set[tuple[str, str]] = set()
        present = [s for s in self.states.values() if s.present]
        for c in self.traci.simulation.getCollisions():
            pair = tuple(sorted((c.collider, c.victim)))
            a, b = self.states.get(pair[0]), self.states.get(pair[1])
            if a is not None and b is not None and a.present and b.present and (a.overridden or b.overridden) \
                    and not boxes_overlap(box_corners(a.x, a.y, a.psi, a.spec.length, a.spec.width),
                                          box_corners(b.x, b.y, b.psi, b.spec.length, b.spec.width)):
                if pair not in self._touching and pair not in self._unconfirmed_pairs:
                    self.unconfirmed.append(CollisionEvent(
                        now, pair[0], pair[1], "sumo-unconfirmed",
                        f"SUMO {c.type} collision on {c.lane} at {c.pos:.3f} m; our footprints do not touch"))
                self._unconfirmed_now.add(pair)
                continue
            touching.add(pair)
            if pair not in self._touching:
                new.append(CollisionEvent(now, pair[0], pair[1], "sumo"))
        tracks = self._tracks
        for i, a in enumerate(present):
            ca = None
            ra = tracks[a.id].radius
            for b in present[i + 1 :]:
                reach = ra + tracks[b.id].radius  # circumscribed circles
                if (a.x - b.x) ** 2 + (a.y - b.y) ** 2 > reach * reach:
                    continue
                ca = box_corners(a.x, a.y, a.psi, a.spec.length, a.spec.width) if ca is None else ca
                cb = box_corners(b.x, b.y, b.psi, b.spec.length, b.spec.width)
                if boxes_overlap(ca, cb):
                    pair = tuple(sorted((a.id, b.id)))
                    if pair not in touching and pair not in self._touching:
                        new.append(CollisionEvent(now, pair[0], pair[1], "footprint"))
                    touching.add(pair)
        self._touching = touching
        self._unconfirmed_pairs, self._unconfirmed_now = self._unconfirmed_now, set()
        self.collisions.extend(new)
        return new

    @staticmethod
    def _window(st: VehicleState) -> list[str]:
        route = st.spec.route
        return [route[(st.lap_pos + k) % len(route)] for k in range(ROUTE_WINDOW)]

    def take_control(self, vid: str) -> None:
        """Switch SUMO's own control of a vehicle off (no speed checks, no lane changes): its drivers set its
        pose every step (`sim.drivers.take_control`)."""
        self.traci.vehicle.setSpeedMode(vid, 0)
        self.traci.vehicle.setLaneChangeMode(vid, 0)

    # ----------------------------------------------------------------------------------------------- queries
    @property
    def egos(self) -> list[VehicleState]:
        if self._ego_ids is None or self._ego_scenario is not self.scenario:
            self._ego_ids = [v.id for v in self.scenario.egos]  # (Scenario.egos filters the vehicles per call)
            self._ego_scenario = self.scenario
        states = self.states
        return [states[vid] for vid in self._ego_ids]

    def others(self, vid: str) -> list[VehicleState]:
        """Present vehicles other than `vid`."""
        return [s for k, s in self.states.items() if k != vid and s.present]

    def egos_done(self) -> bool:
        """Every ego has finished its laps (False while an ego has not departed)."""
        laps = self.scenario.episode.ego_laps
        if laps is None:
            return False
        for st in self.egos:
            if st.departed_at is None or (st.laps < laps and st.present):
                return False
        return True

    def episode_over(self) -> bool:
        """Laps done for every ego, or max_time reached."""
        mt = self.scenario.episode.max_time
        return self.egos_done() or (mt is not None and self.time >= mt - 1e-9)
