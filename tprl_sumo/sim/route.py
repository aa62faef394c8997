"""Lane geometry along a route, from the SUMO net: lane centre lines chained through junction internal lanes.

`RouteGeometry` gives the route's Frenet frame (reference = centre line of lane 0), each lane's centre line,
lane widths and the lap length; it maps any (x, y) to route coordinates (s, d) and lane index, and a route
position (s, lane) to the SUMO lane there (`sumo_lane`: the edge and lane hint the World gives moveToXY).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from tprl_sumo.sim.frenet import FrenetFrame

__all__ = ["RouteGeometry", "SumoLane", "read_net", "route_geometry"]


@lru_cache(maxsize=8)
def read_net(net_file: str):
    """sumolib net with internal lanes (cached: parsing is slow and nets are immutable)."""
    import sumolib

    return sumolib.net.readNet(str(net_file), withInternal=True)


def _follow(net, lane, to_edge_id: str, to_index: int) -> list:
    """Internal lanes from `lane` to `to_edge_id`'s lane `to_index` (empty if directly connected)."""
    best = None
    for conn in lane.getOutgoing():
        to_lane = conn.getToLane()
        if to_lane.getEdge().getID() != to_edge_id:
            continue
        if best is None or (to_lane.getIndex() == to_index and best.getToLane().getIndex() != to_index):
            best = conn
    if best is None:
        return []
    vias = []
    via_id = best.getViaLaneID()
    while via_id:
        via = net.getLane(via_id)
        vias.append(via)
        nxt = [c for c in via.getOutgoing() if c.getViaLaneID()]
        via_id = nxt[0].getViaLaneID() if nxt else ""
    return vias


@dataclass(frozen=True)
class SumoLane:
    """One SUMO lane a route lane passes: moveToXY's edge + lane hint for it, and its end segments.

    SUMO matches a point to a lane only where the point projects perpendicularly onto the lane's shape; at a
    joint where two lanes meet at an angle, a point on the outer side of the bend projects onto neither, and
    SUMO then picks another lane through the junction or none. `inside` moves such a point onto the lane's range.
    """

    lane_id: str
    edge_id: str
    index: int  # lane index within its edge
    route_pos: int  # position in the route of the edge the lane is on, or leaves (a junction's internal lane)
    first: tuple[float, float, float, float]  # first segment: start x, y [m] and unit direction
    last: tuple[float, float, float, float]  # last segment: end x, y [m] and unit direction
    shape: tuple[tuple[float, float], ...]  # the lane's centre line [m]

    def distance(self, x: float, y: float) -> float:
        """Distance [m] of (x, y) from the lane's centre line (SUMO takes a lane hint only within half a lane
        width of it)."""
        best = math.inf
        ax, ay = self.shape[0]
        for bx, by in self.shape[1:]:
            ux, uy = bx - ax, by - ay
            ln2 = ux * ux + uy * uy
            t = ((x - ax) * ux + (y - ay) * uy) / ln2 if ln2 > 0.0 else 0.0
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            ex, ey = x - ax - t * ux, y - ay - t * uy
            best = min(best, ex * ex + ey * ey)
            ax, ay = bx, by
        return math.sqrt(best)

    def inside(self, x: float, y: float, margin: float = 1e-4) -> tuple[float, float]:
        """(x, y) [m], moved along the lane by the least distance (+ `margin` [m]) that puts it between the
        perpendiculars at the lane's two ends (unchanged when it already is)."""
        ax, ay, ux, uy = self.first
        along = (x - ax) * ux + (y - ay) * uy
        if along < 0.0:
            return x + (margin - along) * ux, y + (margin - along) * uy
        bx, by, vx, vy = self.last
        past = (x - bx) * vx + (y - by) * vy
        if past > 0.0:
            return x - (past + margin) * vx, y - (past + margin) * vy
        return x, y


def _sumo_lane(lane, route_pos: int) -> SumoLane:
    shape = np.asarray(lane.getShape(), dtype=float)
    steps = np.diff(shape, axis=0)
    lengths = np.hypot(steps[:, 0], steps[:, 1])
    nonzero = np.flatnonzero(lengths > 1e-12)  # (a lane shape may repeat a point: its direction is the next one)
    if len(nonzero):
        u, v = steps[nonzero[0]] / lengths[nonzero[0]], steps[nonzero[-1]] / lengths[nonzero[-1]]
    else:  # a lane of no length: no direction to move along
        u = v = np.zeros(2)
    return SumoLane(lane.getID(), lane.getEdge().getID(), lane.getIndex(), route_pos,
                    (float(shape[0][0]), float(shape[0][1]), float(u[0]), float(u[1])),
                    (float(shape[-1][0]), float(shape[-1][1]), float(v[0]), float(v[1])),
                    tuple((float(px), float(py)) for px, py in shape))


@dataclass
class LaneChain:
    """One lane index followed along the route: its lanes (normal + internal) and centre line.

    `starts[j]` is where SUMO lane `sumo_lanes[j]` (id `lane_ids[j]`) begins, as s on the route's reference line
    (lane 0's centre) [m]: 0 for the first lane, non-decreasing.
    """

    index: int
    lane_ids: list[str]
    frame: FrenetFrame
    starts: list[float] = field(default_factory=list)
    sumo_lanes: list[SumoLane] = field(default_factory=list)


class RouteGeometry:
    """Geometry of one lap (or one trip) of a route.

    Args:
        net_file: the SUMO .net.xml.
        edges: the route's edge ids (one lap for a loop).
        closed: the route is a loop (last edge connects back to the first).
    """

    def __init__(self, net_file: str | Path, edges: tuple[str, ...], closed: bool) -> None:
        net = read_net(str(net_file))
        self.edges = tuple(edges)
        self.closed = closed
        self.n_lanes = min(net.getEdge(e).getLaneNumber() for e in edges)
        self.lane_width = float(np.mean([ln.getWidth() for e in edges for ln in net.getEdge(e).getLanes()]))
        self.chains: list[LaneChain] = []
        n = len(edges)
        # per lane index: the chain offset where each route edge starts; each SUMO lane's first point as
        # (chain offset, x, y, route position of its edge, sumolib lane)
        edge_offsets: list[list[float]] = []
        lane_firsts: list[list[tuple[float, float, float, int, Any]]] = []
        frames: list[FrenetFrame] = []
        for k in range(self.n_lanes):
            pts: list[np.ndarray] = []
            offsets: list[float] = []
            firsts: list[tuple[float, float, float, int, Any]] = []
            total = 0.0
            for i, e in enumerate(edges):
                lane = net.getEdge(e).getLane(k)
                seq = [lane]
                if closed or i + 1 < n:
                    seq += _follow(net, lane, edges[(i + 1) % n], k)
                offsets.append(total)
                for ln in seq:
                    shape = np.asarray(ln.getShape(), dtype=float)
                    firsts.append((total, float(shape[0][0]), float(shape[0][1]), i, ln))
                    if pts and np.linalg.norm(pts[-1][-1] - shape[0]) < 1e-6:
                        shape = shape[1:]
                    if len(shape):
                        if pts:
                            total += float(np.linalg.norm(shape[0] - pts[-1][-1]))
                        total += float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))
                        pts.append(shape)
            frames.append(FrenetFrame(np.vstack(pts), closed=closed))
            edge_offsets.append(offsets)
            lane_firsts.append(firsts)
        ref = frames[0]
        edge_start = edge_offsets[0]
        for k in range(self.n_lanes):
            # where each SUMO lane begins on the reference line: lane 0's own offsets; another lane's first
            # point projected near lane 0's position of the same edge (a route may pass a junction twice)
            chain = LaneChain(index=k, lane_ids=[], frame=frames[k])
            prev = 0.0
            for j, (offset, x, y, i, ln) in enumerate(lane_firsts[k]):
                if k == 0:
                    s = offset
                else:
                    s, _ = ref.project_point(x, y, edge_start[i] + offset - edge_offsets[k][i])
                    if closed and s < prev - 0.5 * ref.length:
                        s += ref.length  # the lap's last lanes, projected across the lap's start
                s = 0.0 if j == 0 else max(s, prev)
                chain.lane_ids.append(ln.getID())
                chain.starts.append(s)
                chain.sumo_lanes.append(_sumo_lane(ln, i))
                prev = s
            self.chains.append(chain)
        self.frame = self.chains[0].frame
        self.length = self.frame.length
        #: start of each route edge (by position in `edges`) along the reference line [m]
        self.edge_start = np.asarray(edge_start)
        # lane_bounds / road_bounds of the route's lanes, computed once (asked per vehicle and step)
        self._lane_bounds = [self._bounds(k) for k in range(self.n_lanes)]
        self._road_bounds = (-0.5 * self.lane_width, (self.n_lanes - 0.5) * self.lane_width)

    # --------------------------------------------------------------------------------------------- mapping
    def lane_centre_d(self, k: int) -> float:
        """Nominal lateral offset of lane k's centre from the reference line [m]."""
        return k * self.lane_width

    def to_frenet(self, x: float, y: float, s_hint: float | None = None) -> tuple[float, float]:
        """Route coordinates of a point: s along lane 0's centre [m], d to the left of it [m]."""
        if s_hint is None:
            return self.frame.project(x, y)
        return self.frame.project_point(x, y, s_hint)

    def edge_hint(self, lap_pos: int, lane_pos: float) -> float:
        """A first guess of s from the position of the current edge in the route and the lane position [m]."""
        i = lap_pos % len(self.edges)
        return float(self.edge_start[i] + max(lane_pos, 0.0))

    def sumo_lane(self, s: float, k: int) -> SumoLane:
        """The SUMO lane of route lane `k` at reference position `s` [m] (wrapped on loops; before the start:
        the first lane)."""
        chain = self.chains[k]
        j = bisect.bisect_right(chain.starts, s) - 1
        return chain.sumo_lanes[j if j > 0 else 0]

    def sumo_lane_at(self, x: float, y: float, s: float, d: float) -> SumoLane:
        """The SUMO lane that contains the point (x, y) [m] at route coordinates (s, d) [m]: the lane of the route
        lane d falls in; near a lane boundary the nearer of the two lanes' centre lines (in a junction two route
        lanes' junction lanes need not be one lane width apart, and SUMO takes a hint only within half a lane
        width of the lane)."""
        q = d / self.lane_width + 0.5
        k = math.floor(q)
        n = self.n_lanes
        lane = self.sumo_lane(s, 0 if k < 0 else (n - 1 if k >= n else k))
        frac = q - k
        other = k - 1 if frac < 0.2 else (k + 1 if frac > 0.8 else -1)
        if 0 <= k < n and 0 <= other < n:
            alt = self.sumo_lane(s, other)
            if alt.distance(x, y) < lane.distance(x, y):
                return alt
        return lane

    def lane_index(self, d: float) -> int:
        """Lane that contains lateral offset d, clipped to the route's lanes."""
        k = math.floor(d / self.lane_width + 0.5)
        return 0 if k < 0 else (self.n_lanes - 1 if k >= self.n_lanes else k)

    def lane_bounds(self, k: int) -> tuple[float, float]:
        """(right, left) boundary offsets of lane k [m]."""
        if type(k) is int and 0 <= k < self.n_lanes:
            return self._lane_bounds[k]
        return self._bounds(k)

    def _bounds(self, k: int) -> tuple[float, float]:
        c = self.lane_centre_d(k)
        return c - 0.5 * self.lane_width, c + 0.5 * self.lane_width

    def road_bounds(self) -> tuple[float, float]:
        """(right, left) boundary offsets of the whole road [m]."""
        return self._road_bounds


@lru_cache(maxsize=32)
def route_geometry(net_file: str, edges: tuple[str, ...], closed: bool) -> RouteGeometry:
    """Cached `RouteGeometry` (one per distinct route of a scenario)."""
    return RouteGeometry(net_file, edges, closed)
