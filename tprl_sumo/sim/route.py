"""Lane geometry along a route, from the SUMO net: lane centre lines chained through junction internal lanes.

`RouteGeometry` gives the route's Frenet frame (reference = centre line of lane 0), each lane's centre line,
lane widths and the lap length; it maps any (x, y) to route coordinates (s, d) and lane index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from tprl_sumo.sim.frenet import FrenetFrame

__all__ = ["RouteGeometry", "read_net", "route_geometry"]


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


@dataclass
class LaneChain:
    """One lane index followed along the route: its lanes (normal + internal) and centre line."""

    index: int
    lane_ids: list[str]
    frame: FrenetFrame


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
        edge_start: list[float] = []
        for k in range(self.n_lanes):
            pts: list[np.ndarray] = []
            ids: list[str] = []
            starts: list[float] = []
            total = 0.0
            n = len(edges)
            for i, e in enumerate(edges):
                lane = net.getEdge(e).getLane(k)
                seq = [lane]
                if closed or i + 1 < n:
                    seq += _follow(net, lane, edges[(i + 1) % n], k)
                starts.append(total)
                for ln in seq:
                    shape = np.asarray(ln.getShape(), dtype=float)
                    if pts and np.linalg.norm(pts[-1][-1] - shape[0]) < 1e-6:
                        shape = shape[1:]
                    if len(shape):
                        if pts:
                            total += float(np.linalg.norm(shape[0] - pts[-1][-1]))
                        total += float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))
                        pts.append(shape)
                    ids.append(ln.getID())
            xy = np.vstack(pts)
            self.chains.append(LaneChain(index=k, lane_ids=ids, frame=FrenetFrame(xy, closed=closed)))
            if k == 0:
                edge_start = starts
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
