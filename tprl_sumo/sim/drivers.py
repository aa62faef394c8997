"""Simple override drivers: our code sets the ego's pose and speed every step; SUMO's control of it is off.

`LaneKeepOverride` moves the ego along its lane centre with an IDM speed law. It exists to prove and exercise
the override path (SUMO traffic reacts to a moved ego) and as a cheap scripted ego; the planner-based driver
(hybrid A* + MPC + emergency brake) lives in `tprl_sumo.planning`.
"""

from __future__ import annotations

import math

from tprl_sumo.geometry import front_bumper
from tprl_sumo.sim.world import BumperPose, World

__all__ = ["LaneKeepOverride", "idm_accel", "take_control"]


def take_control(world: World, vid: str) -> None:
    """Switch SUMO's own control of a vehicle off: no speed checks, no lane changes (the world's `take_control`:
    SUMO for `World`; for the decision server's FrameWorld, the client's simulator is told in each reply)."""
    world.take_control(vid)


def idm_accel(v: float, v0: float, gap: float | None, dv: float, a_max: float, b: float,
              t_headway: float = 1.0, s0: float = 0.1) -> float:
    """Intelligent Driver Model acceleration [m/s^2]; gap = bumper gap to the leader [m], dv = v - v_leader."""
    free = 1.0 - (v / max(v0, 1e-6)) ** 4
    if gap is None:
        return a_max * free
    s_star = s0 + max(0.0, v * t_headway + v * dv / (2.0 * math.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 1e-3)) ** 2)


def leader(world: World, vid: str, lane: int | None = None, horizon: float = 10.0):
    """Nearest present vehicle ahead in `lane` (default: the vehicle's own) on the same route; with its gap.

    Returns (state, bumper_gap [m]) or (None, None).
    """
    me = world.states[vid]
    lane = me.lane if lane is None else lane
    best, best_gap = None, None
    for o in world.others(vid):
        if o.geometry is not me.geometry or o.lane != lane:
            continue
        ds = me.geometry.frame.signed_gap(me.s, o.s)
        if 0.0 < ds <= horizon:
            gap = ds - 0.5 * (me.spec.length + o.spec.length)
            if best_gap is None or gap < best_gap:
                best, best_gap = o, gap
    return best, best_gap


class LaneKeepOverride:
    """Drive along the current lane centre at the IDM speed behind the leader, or at a fixed `speed` [m/s].

    The driver integrates its own Frenet state (s, d) of the vehicle centre: arc length at offset d advances
    the reference by v dt / (1 - kappa d), so the speed along an inner or outer lane is the commanded one.
    """

    name = "override"

    def __init__(self, speed: float | None = None) -> None:
        self.speed = speed
        self._v: dict[str, float] = {}
        self._s: dict[str, float] = {}
        self._d: dict[str, float] = {}

    def attach(self, world: World, vid: str) -> None:
        take_control(world, vid)
        st = world.states[vid]
        self._v[vid] = st.speed
        self._s[vid] = st.s
        self._d[vid] = st.geometry.lane_centre_d(st.lane)

    def control(self, world: World, vid: str) -> BumperPose:
        st = world.states[vid]
        spec = st.spec
        dt = world.step_length
        v = self._v[vid]
        if self.speed is not None:
            v_new = self.speed
        else:
            lead, gap = leader(world, vid)
            a = idm_accel(v, spec.desired_speed, gap, v - (lead.speed if lead else v), spec.max_accel,
                          spec.max_decel, t_headway=spec.tau, s0=spec.min_gap)
            a = max(-spec.emergency_decel, min(spec.max_accel, a))
            v_new = max(0.0, v + a * dt)
        self._v[vid] = v_new
        frame = st.geometry.frame
        d = self._d[vid]
        stretch = 1.0 - frame.curvature_at(self._s[vid]) * d
        self._s[vid] = frame.wrap(self._s[vid] + 0.5 * (v + v_new) * dt / max(stretch, 0.2))
        x, y, psi = frame.pose_at(self._s[vid], d)
        fx, fy = front_bumper(x, y, psi, spec.length)  # SUMO takes the front bumper; the body lies along the lane
        return BumperPose(fx, fy, psi, v_new)
