"""Routes found in a net for a new scenario: the longest loop where the net has one, else the longest trip.

Only normal edges with a lane open to the scenario vehicles' class (`scenario.VCLASS`) count, joined where a
connection links lanes open to it: the routes found are the ones `tprl scenario check` accepts.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Any

from tprl_sumo.scenario import VCLASS

__all__ = ["FoundRoute", "find_route", "successors"]

#: nets with more drivable edges than this are searched from this many start edges (in id order)
MAX_STARTS = 400


@dataclass(frozen=True)
class FoundRoute:
    """Edge ids of a route and whether it is a loop (the last edge leads to the first)."""

    edges: tuple[str, ...]
    loop: bool
    length: float  # [m] along the edges (junctions not counted)
    min_lanes: int  # the fewest lanes open to VCLASS on any of its edges


def _open_lanes(edge: Any) -> int:
    return sum(1 for ln in edge.getLanes() if ln.allows(VCLASS))


def successors(edge: Any) -> list[Any]:
    """The normal edges a VCLASS vehicle can drive to from `edge` (in id order)."""
    out = []
    for to, conns in edge.getOutgoing().items():
        if to.getFunction() != "internal" and _open_lanes(to) and any(
                c.getFromLane().allows(VCLASS) and c.getToLane().allows(VCLASS) for c in conns):
            out.append(to)
    return sorted(out, key=lambda e: e.getID())


def _shortest(start: Any, goal_ids: set[str] | None) -> dict[str, tuple[float, list[str]]]:
    """Dijkstra over edges from `start`'s successors: edge id -> (length to its end [m], path of ids). Stops at
    the first goal reached when `goal_ids` is given."""
    best: dict[str, tuple[float, list[str]]] = {}
    heap = [(e.getLength(), e.getID(), [e.getID()], e) for e in successors(start)]
    heapq.heapify(heap)
    while heap:
        dist, eid, path, e = heapq.heappop(heap)
        if eid in best:
            continue
        best[eid] = (dist, path)
        if goal_ids is not None and eid in goal_ids:
            break
        for nxt in successors(e):
            if nxt.getID() not in best:
                heapq.heappush(heap, (dist + nxt.getLength(), nxt.getID(), [*path, nxt.getID()], nxt))
    return best


def _route(net: Any, ids: list[str], loop: bool) -> FoundRoute:
    edges = [net.getEdge(i) for i in ids]
    return FoundRoute(tuple(ids), loop, sum(e.getLength() for e in edges), min(_open_lanes(e) for e in edges))


def _simple_loops(starts: list[Any], budget: int) -> tuple[list[list[str]], bool]:
    """Simple loops (no edge twice), each listed once from its smallest edge id, found by depth-first search
    within `budget` expansions; (loops, whether the search finished)."""
    loops: list[list[str]] = []
    left = budget
    for s in starts:
        sid = s.getID()
        stack: list[tuple[Any, list[str], set[str]]] = [(s, [sid], {sid})]
        while stack:
            e, path, seen = stack.pop()
            left -= 1
            if left < 0:
                return loops, False
            for nxt in successors(e):
                nid = nxt.getID()
                if nid == sid:
                    loops.append(path)
                elif nid > sid and nid not in seen:
                    stack.append((nxt, [*path, nid], seen | {nid}))
    return loops, True


def find_route(net: Any, budget: int = 200_000) -> FoundRoute | None:
    """The route a new scenario drives: the best loop (the most lanes on every edge, then the longest); without
    a loop the longest of the shortest trips; None when no edge is drivable. Every simple loop is compared when
    a search of `budget` steps finds them all, else the shortest loop through each edge. Deterministic."""
    starts = sorted((e for e in net.getEdges() if e.getFunction() != "internal" and _open_lanes(e)),
                    key=lambda e: e.getID())
    if not starts:
        return None
    found, complete = _simple_loops(starts, budget)
    candidates = [_route(net, ids, True) for ids in found]
    if not complete:
        for e in starts[:MAX_STARTS]:
            reached = _shortest(e, {e.getID()})
            if e.getID() in reached:
                path = reached[e.getID()][1]
                candidates.append(_route(net, [e.getID(), *path[:-1]], True))  # from e to the edge before it
    if candidates:
        return max(candidates, key=lambda r: (r.min_lanes, r.length, r.edges))
    trips = []
    for e in starts[:MAX_STARTS]:
        for _dist, path in _shortest(e, None).values():
            trips.append(_route(net, [e.getID(), *path], False))
    if not trips:
        return _route(net, [starts[0].getID()], False)
    return max(trips, key=lambda r: (r.length, r.min_lanes, r.edges))
