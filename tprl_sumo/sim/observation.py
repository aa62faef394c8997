"""The paper's observation of an ego: o = {r_s, r_d, d_l, d_r, v}.

- r_s [m]: longitudinal distance along the ego's route from the ego's centre to the relevant vehicle's centre
  (+ = ahead). On a loop it is the shortest signed distance, so a vehicle just overtaken is slightly behind.
- r_d [m]: lateral offset of the relevant vehicle minus the ego's (+ = it is to the left).
- d_l, d_r [m]: distance from the ego's centre to the left / right boundary of the lane it is in.
- v [m/s]: ego speed.

The relevant vehicle is the present vehicle with the smallest |r_s| within `sensing_range`; with none in range,
r_s = +sensing_range and r_d = 0 (a free road ahead). Vehicles on another route are projected onto the ego's
route and ignored when they are off its road.
"""

from __future__ import annotations

import numpy as np

from tprl_sumo.sim.world import VehicleState, World

__all__ = ["OBS_NAMES", "relative_to", "nearest_vehicles", "paper_observation"]

OBS_NAMES = ("r_s", "r_d", "d_l", "d_r", "v")
#: [lane widths] other vehicles closer than this (Euclidean) are also located on the road near the ego (4 m on the
#: model-car nets' 0.5 m lanes: the size of their junctions and the distance between two passes of one road)
LOCAL_RANGE_LANES = 8.0


def relative_to(ego: VehicleState, other: VehicleState) -> tuple[float, float] | None:
    """(r_s, r_d) of `other` in the ego's route frame [m], or None when it is off the ego's road.

    A route may pass the same road or junction more than once per lap (the crossroad's does), so the
    difference of route positions is not always the physical one. The other vehicle is therefore also
    projected onto the ego's route near the ego; when that puts it on the ego's road closer than its route
    position does, the local relation wins (it is physically there).

    The result is remembered on the ego's state for the values it depends on (the policy, the driver and the
    observation each ask for the same pair in a step).
    """
    key = (ego.x, ego.y, ego.s, ego.d, other.x, other.y, other.s, other.d, ego.geometry, other.geometry)
    memo = ego._relative
    hit = memo.get(other.id)
    if hit is not None and hit[0] == key:
        return hit[1]
    rel = _relative_to(ego, other)
    memo[other.id] = (key, rel)
    return rel


def _relative_to(ego: VehicleState, other: VehicleState) -> tuple[float, float] | None:
    g = ego.geometry
    lo, hi = g.road_bounds()
    margin = 0.5 * g.lane_width
    local = LOCAL_RANGE_LANES * g.lane_width
    dx, dy = other.x - ego.x, other.y - ego.y
    local_ok = False
    if dx * dx + dy * dy < local * local:  # physically close: where is it on my road here?
        s_loc, d_loc = g.frame.project_point(other.x, other.y, ego.s)
        local_ok = lo - margin <= d_loc <= hi + margin
    if other.geometry is g:
        gap = g.frame.signed_gap(ego.s, other.s)
        if local_ok:
            gap_loc = g.frame.signed_gap(ego.s, s_loc)
            if abs(gap_loc) < abs(gap) - g.lane_width:  # (by more than a lane width: physically elsewhere)
                return gap_loc, d_loc - ego.d
        return gap, other.d - ego.d
    if not local_ok:
        s_loc, d_loc = g.frame.project(other.x, other.y)
        if d_loc < lo - margin or d_loc > hi + margin:
            return None
    return g.frame.signed_gap(ego.s, s_loc), d_loc - ego.d


def nearest_vehicles(world: World, vid: str, sensing_range: float = 10.0) -> list[tuple[float, float, float]]:
    """(r_s, r_d, relative speed) of every vehicle on the ego's road within range, nearest |r_s| first [m, m, m/s]."""
    ego = world.states[vid]
    out = []
    for o in world.others(vid):
        rel = relative_to(ego, o)
        if rel is not None and abs(rel[0]) <= sensing_range:
            out.append((rel[0], rel[1], o.speed - ego.speed))
    out.sort(key=lambda r: abs(r[0]))
    return out


def paper_observation(world: World, vid: str, sensing_range: float = 10.0,
                      near: list[tuple[float, float, float]] | None = None) -> np.ndarray:
    """o = [r_s, r_d, d_l, d_r, v] in SI units (see module docstring); float32. `near`: precomputed
    `nearest_vehicles` (so callers that need them too compute them once)."""
    ego = world.states[vid]
    near = nearest_vehicles(world, vid, sensing_range) if near is None else near
    r_s, r_d = (near[0][0], near[0][1]) if near else (sensing_range, 0.0)
    right, left = ego.geometry.lane_bounds(ego.lane)
    return np.array([r_s, r_d, left - ego.d, ego.d - right, ego.speed], dtype=np.float32)
