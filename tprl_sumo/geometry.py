"""Plane geometry that the simulation, the planner, the rules and the replay share: each rule written once.

A leaf module: it imports only numpy and the standard library (nothing from tprl_sumo), so every package of
the chain may use it. (The standalone bundle player `replay/bundle_play.py` keeps its own two-line copies of
`front_bumper` and `sumo_angle`: it is shipped inside replay bundles and imports only traci and the stdlib.)

Conventions (docs/architecture.md): SI units; headings ``psi`` [rad] counter-clockwise from +x; SUMO angles
[deg] clockwise from north; SUMO positions are the front bumper, our vehicle states the body centre.

Scalar functions take and return plain floats and use `math` only: they are called per vehicle and step (world
step, labels, emergency brake), where a numpy call costs ~1 us. The ``_array`` forms are vectorised.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "wrap_angle",
    "sumo_angle",
    "sumo_angle_array",
    "psi_from_sumo_angle",
    "front_bumper",
    "centre_from_bumper",
    "box_corners",
    "box_corners_array",
    "quintic_step",
    "quintic_step_slope",
    "safe_distance",
]

FloatArray = NDArray[np.float64]


# ------------------------------------------------------------------------------------------------ angles
def wrap_angle(angle: ArrayLike) -> FloatArray | float:
    """Angles [rad] wrapped into [-pi, pi) (a float for a scalar, else an array of the same shape)."""
    a = np.asarray(angle, dtype=float)
    out = (a + np.pi) % (2.0 * np.pi) - np.pi
    return float(out) if out.ndim == 0 else out


def sumo_angle(psi: float) -> float:
    """SUMO vehicle angle [deg, clockwise from north, in [0, 360)] of a heading ``psi`` [rad, CCW from +x].

    SUMO's moveToXY reduces any angle into [0, 360) itself in the same way, so passing this value is the
    same as passing the raw ``90 - degrees(psi)``.
    """
    deg = (90.0 - math.degrees(psi)) % 360.0
    return 0.0 if deg >= 360.0 else deg  # a tiny negative % 360 rounds up to 360.0


def sumo_angle_array(psi: ArrayLike) -> FloatArray | float:
    """`sumo_angle` of an array of headings [rad] -> [deg] (a float for a scalar)."""
    deg = (90.0 - np.degrees(np.asarray(psi, dtype=float))) % 360.0
    deg = np.where(deg >= 360.0, 0.0, deg)  # -1e-17 % 360 rounds to 360.0
    return float(deg) if deg.ndim == 0 else deg


def psi_from_sumo_angle(angle_deg: ArrayLike) -> FloatArray | float:
    """Heading [rad, counter-clockwise from +x, in [-pi, pi)] from SUMO angles [deg, clockwise from north]."""
    return wrap_angle(np.radians(90.0 - np.asarray(angle_deg, dtype=float)))


# -------------------------------------------------------------------------------------- reference points
def front_bumper(x: float, y: float, psi: float, length: float) -> tuple[float, float]:
    """Front-bumper centre [m] (SUMO's vehicle position) of a body of ``length`` [m] centred at (x, y) [m]."""
    h = 0.5 * length
    return x + h * math.cos(psi), y + h * math.sin(psi)


def centre_from_bumper(fx: float, fy: float, psi: float, length: float) -> tuple[float, float]:
    """Body centre [m] from the front-bumper centre (fx, fy) [m] (inverse of `front_bumper`)."""
    h = 0.5 * length
    return fx - h * math.cos(psi), fy - h * math.sin(psi)


# ----------------------------------------------------------------------------------------- oriented boxes
def box_corners(x: float, y: float, psi: float, length: float, width: float,
                back: float | None = None) -> FloatArray:
    """Corners ``(4, 2)`` [m] of a ``length`` x ``width`` [m] box heading ``psi`` [rad] from a reference point.

    ``back`` [m] is the distance from the reference point (x, y) back to the rear edge along the heading
    (``None``: ``length / 2``, the box's centre). Order: rear-right, front-right, front-left, rear-left
    (counter-clockwise, a positively oriented polygon for shapely); the same arithmetic as `box_corners_array`.
    """
    c, s = math.cos(psi), math.sin(psi)
    r = -0.5 * length if back is None else -back
    f = length + r
    hw = 0.5 * width
    return np.array((
        (x + c * r + s * hw, y + s * r - c * hw),
        (x + c * f + s * hw, y + s * f - c * hw),
        (x + c * f - s * hw, y + s * f + c * hw),
        (x + c * r - s * hw, y + s * r + c * hw),
    ))


def box_corners_array(x: ArrayLike, y: ArrayLike, psi: ArrayLike, length: float, width: float,
                      back: float | None = None) -> FloatArray:
    """`box_corners` of many poses: x, y [m], psi [rad] broadcast to a shape ``S`` -> corners ``S + (4, 2)``."""
    xa, ya, pa = (np.asarray(v, dtype=float) for v in (x, y, psi))
    c, s = np.cos(pa), np.sin(pa)
    r = -0.5 * length if back is None else -back
    f = length + r
    hw = 0.5 * width
    lon = np.array([r, f, f, r])
    lat = np.array([-hw, -hw, hw, hw])
    out = np.empty(np.broadcast_shapes(xa.shape, ya.shape, pa.shape) + (4, 2), dtype=float)
    out[..., 0] = xa[..., None] + c[..., None] * lon - s[..., None] * lat
    out[..., 1] = ya[..., None] + s[..., None] * lon + c[..., None] * lat
    return out


# ----------------------------------------------------------------------------------- lane-change profile
def quintic_step(u):
    """The quintic lane-change profile ``10 u^3 - 15 u^4 + 6 u^5``: 0 -> 1 for u in [0, 1] [-].

    It is the lowest-degree polynomial step with zero slope and zero curvature at both ends, so a lateral shift
    ``d0 + (d1 - d0) quintic_step(s / L)`` starts and ends aligned with the lane and with zero steering.
    Plain arithmetic: works on floats (no numpy) and on arrays alike. No clipping: callers clip u.
    """
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def quintic_step_slope(u):
    """Derivative of `quintic_step` with respect to u: ``30 u^2 (1 - u)^2`` [-] (floats or arrays)."""
    return 30.0 * u * u * (1.0 - u) ** 2


# ------------------------------------------------------------------------------------------- safe gap
def safe_distance(
    v_follower: float, v_leader: float, reaction_time: float, follower_decel: float, leader_decel: float,
    min_gap: float,
) -> float:
    """Required bumper gap [m] from a follower at ``v_follower`` [m/s] to a leader at ``v_leader`` [m/s].

    RSS / Rizaldi-style: the follower drives on for ``reaction_time`` [s] and then brakes at ``follower_decel``
    [m/s^2], the leader brakes at once at ``leader_decel`` [m/s^2]; the gap must cover the difference of the
    stopping distances, never less than ``min_gap`` [m]:
    ``max(0, v_f t_r + v_f^2 / (2 b_f) - v_l^2 / (2 b_l)) + min_gap``.
    Used by the rule labels (sd_front / sd_rear) and by the emergency brake (reaction = one step).
    """
    need = v_follower * reaction_time + v_follower * v_follower / (2.0 * follower_decel) - (
        v_leader * v_leader / (2.0 * leader_decel)
    )
    return (need if need > 0.0 else 0.0) + min_gap
