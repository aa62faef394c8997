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

__all__ = ["OBS_NAMES", "relative_to", "relevant_vehicle", "paper_observation"]

OBS_NAMES = ("r_s", "r_d", "d_l", "d_r", "v")
LOCAL_RANGE = 4.0  # [m] other vehicles closer than this (Euclidean) are also located on the road near the ego


def relative_to(ego: VehicleState, other: VehicleState) -> tuple[float, float] | None:
    """(r_s, r_d) of `other` in the ego's route frame [m], or None when it is off the ego's road.

    A route may pass the same road or junction more than once per lap (the crossroad's does), so the
    difference of route positions is not always the physical one. The other vehicle is therefore also
    projected onto the ego's route near the ego; when that puts it on the ego's road closer than its route
    position does, the local relation wins (it is physically there).
    """
    g = ego.geometry
    lo, hi = g.road_bounds()
    margin = 0.5 * g.lane_width
    dx, dy = other.x - ego.x, other.y - ego.y
    local_ok = False
    if dx * dx + dy * dy < LOCAL_RANGE * LOCAL_RANGE:  # physically close: where is it on my road here?
        s_loc, d_loc = g.frame.project_point(other.x, other.y, ego.s)
        local_ok = lo - margin <= d_loc <= hi + margin
    if other.geometry is g:
        gap = g.frame.signed_gap(ego.s, other.s)
        if local_ok:
            gap_loc = g.frame.signed_gap(ego.s, s_loc)
            if abs(gap_loc) < abs(gap) - 0.5:
                return gap_loc, d_loc - ego.d
        return gap, other.d - ego.d
    if not local_ok:
        s_loc, d_loc = g.frame.project(other.x, other.y)
        if d_loc < lo - margin or d_loc > hi + margin:
            return None
    return g.frame.signed_gap(ego.s, s_loc), d_loc - ego.d


def relevant_vehicle(world: World, vid: str, sensing_range: float = 10.0):
    """(state, r_s, r_d) of the nearest vehicle by |r_s| within range, or (None, None, None)."""
    ego = world.states[vid]
    best = (None, None, None)
    for o in world.others(vid):
        rel = relative_to(ego, o)
        if rel is None or abs(rel[0]) > sensing_range:
            continue
        if best[0] is None or abs(rel[0]) < abs(best[1]):
            best = (o, rel[0], rel[1])
    return best


def paper_observation(world: World, vid: str, sensing_range: float = 10.0) -> np.ndarray:
    """o = [r_s, r_d, d_l, d_r, v] in SI units (see module docstring); float32."""
    ego = world.states[vid]
    _, r_s, r_d = relevant_vehicle(world, vid, sensing_range)
    if r_s is None:
        r_s, r_d = sensing_range, 0.0
    right, left = ego.geometry.lane_bounds(ego.lane)
    return np.array([r_s, r_d, left - ego.d, ego.d - right, ego.speed], dtype=np.float32)
