"""The World's read side fed from a client's frames instead of SUMO: what the decision server gives the driver,
the policies and the rule book (`tprl serve`, tprl_sumo.bridge.server).

The ego driver, the observation and the labeler only ask a world for `scenario`, `states` (VehicleState per
scenario vehicle), `others(vid)`, `egos`, `time`, `step_length` and `take_control(vid)`. A `FrameWorld` answers
them from one frame per simulation step: each present vehicle's FRONT-BUMPER position (x, y) in the net's frame
[m] and its speed [m/s] (acceleration [m/s^2] optional), an ego's heading psi [rad] once the server drives it.
Every number is turned into route coordinates by the same functions the World uses on SUMO's readings
(`sim.world.place_driven`, `place_overridden`, `advance_route`), so a client that reports SUMO's vehicles
reproduces the in-process run.
"""

from __future__ import annotations

from dataclasses import dataclass

from tprl_sumo.geometry import sumo_angle
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.world import (
    VehicleState,
    advance_route,
    place_driven,
    place_overridden,
    sumo_lane_hint,
    vehicle_states,
)

__all__ = ["FrameWorld", "Reading", "FrameError", "MAX_ROUTE_OFFSET_LANES"]

#: [lane widths] a reported vehicle farther than this from its own route's reference line is refused (a wrong
#: frame, a wrong id or a garbled number; a vehicle that merely leaves the road is much closer)
MAX_ROUTE_OFFSET_LANES = 10.0
#: [s] a frame's time must be the previous frame's plus one step length, within this
TIME_TOLERANCE = 1e-6
#: a reported speed above max(SPEED_FACTOR x the vehicle's desired speed, desired + SPEED_MARGIN [m/s]) is refused
SPEED_FACTOR = 10.0
SPEED_MARGIN = 10.0


class FrameError(ValueError):
    """A frame that is well-formed but does not fit the scenario or the session (an unknown vehicle, a time that
    does not follow the last frame's, a position far off the vehicle's route). `field` names the culprit in the
    frame (e.g. ``vehicles[2].id``); the world is unchanged."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class Reading:
    """One vehicle in one frame: front-bumper centre x, y [m] (SUMO's position), speed [m/s], accel [m/s^2] or
    None (then derived from the speeds, as the World does for a vehicle it moves), heading psi [rad, CCW from +x]
    or None (then the route's tangent half a length behind the bumper, as the World does for SUMO's vehicles)."""

    x: float
    y: float
    speed: float
    accel: float | None = None
    psi: float | None = None


class FrameWorld:
    """The scenario's vehicles as a client reports them, one `update` per simulation step.

    Args:
        scenario: the validated scenario (its net and routes give every vehicle its route frame).

    Vehicles of the scenario that a frame does not list are not present (not departed yet, or arrived for good:
    one that reappears is refused). The egos the server drives (`take_control`) must be reported with their
    heading (the pose the client applied).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.states, self._tracks = vehicle_states(scenario)
        self._ego_ids = [v.id for v in scenario.egos]
        self.controlled: set[str] = set()  # vehicles the server drives (their pose comes from us)
        self._time: float | None = None
        self.step_count = 0
        self.listeners: list = []

    # ---------------------------------------------------------------------------------------- World's API
    @property
    def time(self) -> float:
        """Simulated time of the last frame [s] (0 before the first)."""
        return 0.0 if self._time is None else self._time

    @property
    def step_length(self) -> float:
        return self.scenario.step_length

    @property
    def egos(self) -> list[VehicleState]:
        return [self.states[vid] for vid in self._ego_ids]

    def others(self, vid: str) -> list[VehicleState]:
        """Present vehicles other than `vid`."""
        return [s for k, s in self.states.items() if k != vid and s.present]

    def take_control(self, vid: str) -> None:
        """The server drives `vid` from now on: its client must switch its own control of it off (SUMO: speed
        mode 0, lane-change mode 0) and apply the poses of the replies."""
        self.controlled.add(vid)

    # ------------------------------------------------------------------------------------------- frames
    def check(self, time: float, readings: dict[str, Reading], where: dict[str, str] | None = None) -> None:
        """Raise `FrameError` when a frame would not fit (before any state changes). `where` maps a vehicle id to
        its place in the frame (``vehicles[3]``) for the error's field name."""
        where = where or {}
        dt = self.scenario.step_length
        if self._time is not None and abs(time - (self._time + dt)) > TIME_TOLERANCE:
            raise FrameError("time", f"{time!r} s does not follow the last frame's {self._time!r} s by one step "
                                     f"of {dt!r} s (one frame per simulation step; expected {self._time + dt!r})")
        for vid, r in readings.items():
            at = where.get(vid, vid)
            st = self.states.get(vid)
            if st is None:
                raise FrameError(f"{at}.id", f"{vid!r} is not a vehicle of scenario {self.scenario.name!r} "
                                             f"(its vehicles: {', '.join(self.states)})")
            if not st.present and st.departed_at is not None:
                raise FrameError(f"{at}.id", f"{vid!r} left at {st.departed_at!r} s or later and cannot return "
                                             f"in this session (open a new one)")
            if vid in self.controlled and st.present and r.psi is None:
                raise FrameError(f"{at}.psi", f"required for {vid!r}: the server drives it (send the pose it "
                                              f"applied, front bumper x, y, heading psi [rad], speed)")
            v_ref = st.spec.desired_speed
            v_max = max(SPEED_FACTOR * v_ref, v_ref + SPEED_MARGIN)
            if not -0.1 * v_ref <= r.speed <= v_max:
                raise FrameError(f"{at}.speed", f"{r.speed!r} m/s is implausible for {vid!r} (desired speed "
                                                f"{v_ref:g} m/s; expected -{0.1 * v_ref:.3g} to {v_max:.3g} m/s)")
            if st.present:
                fx, fy = st.front_xy
                reach = v_max * dt + st.geometry.lane_width
                jump = ((r.x - fx) ** 2 + (r.y - fy) ** 2) ** 0.5
                if not jump <= reach:
                    raise FrameError(f"{at}", f"{vid!r} moved {jump:.3f} m in one step (at most {reach:.3f} m: "
                                              f"its top plausible speed times the step plus a lane width)")
            c = self._tracks[vid]
            s_hint = st.s + c.h if st.present else None
            _, d = st.geometry.to_frenet(r.x, r.y, s_hint)
            limit = MAX_ROUTE_OFFSET_LANES * st.geometry.lane_width
            if not abs(d) <= limit:
                raise FrameError(f"{at}", f"({r.x!r}, {r.y!r}) is {abs(d):.3f} m off the route of {vid!r} (at "
                                          f"most {limit:.3f} m, {MAX_ROUTE_OFFSET_LANES:g} lane widths): not the "
                                          f"net's x/y frame, or another vehicle")

    def update(self, time: float, readings: dict[str, Reading]) -> list[str]:
        """Apply one checked frame (`check` first): the listed vehicles are present, the others not. Returns the
        ids that departed with this frame (their state is valid now; attach their drivers)."""
        self._time = float(time)
        self.step_count += 1
        departed = []
        dt = self.scenario.step_length
        for vid, st in self.states.items():
            r = readings.get(vid)
            if r is None:
                if st.present:
                    st.present = False  # arrived (or dropped out of the client's view)
                continue
            c = self._tracks[vid]
            first = not st.present
            if first:
                st.present = True
                st.departed_at = self._time
                departed.append(vid)
            accel = r.accel if r.accel is not None else (0.0 if first else (r.speed - st.speed) / dt)
            if r.psi is not None:
                place_overridden(st, c, r.x, r.y, r.psi, r.speed, accel)
                s_hint = st.s if not first else st.geometry.to_frenet(st.x, st.y)[0]
                s, d = c.project(st.x, st.y, s_hint)
            else:
                hint = st.s + c.h if not first else st.geometry.to_frenet(r.x, r.y)[0]
                s, d = place_driven(st, c, r.x, r.y, hint, r.speed, accel)
            st.overridden = vid in self.controlled
            advance_route(st, c, s, d, first)
        for fn in self.listeners:
            fn(self)
        return departed

    def sumo_hint(self, vid: str, x: float, y: float, psi: float) -> tuple[str, int, float, float, float, int]:
        """What the World gives SUMO's moveToXY for front bumper (x, y) [m], heading psi [rad] of `vid`: (edge,
        lane index, x, y [m] moved onto that lane's range, SUMO angle [deg], the position of the lane's edge in
        the vehicle's route (one lap), which a loop's route window starts at); the search radius is
        `match_range(vid)`."""
        lane, mx, my = sumo_lane_hint(self.states[vid], self._tracks[vid], x, y)
        return lane.edge_id, lane.index, mx, my, sumo_angle(psi), lane.route_pos

    def match_range(self, vid: str) -> float:
        """moveToXY's search radius [m] for `vid` (two lane widths, as the World)."""
        return self._tracks[vid].match_range
