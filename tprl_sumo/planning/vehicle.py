"""Kinematic bicycle model of the ego car, its footprint and pose conversions.

Conventions (shared by the planner, the MPC, the emergency brake and the SUMO override):

- state ``[x, y, psi, v]``: ``(x, y)`` is the centre of the REAR AXLE [m], ``psi`` the heading [rad]
  counter-clockwise from +x, ``v`` the speed [m/s], ``v >= 0`` (forward only);
- inputs ``[a, delta]``: acceleration [m/s^2] and front steering angle [rad];
- dynamics ``x' = v cos psi, y' = v sin psi, psi' = v tan(delta) / wheelbase, v' = a``.

The rear axle is the reference point because there the kinematic bicycle has no side slip: the path it
traces is exactly the arc of curvature ``tan(delta) / wheelbase``, which makes the model integrable in
closed form and keeps the planner's primitives and the MPC's prediction identical to the simulation.

Every function is vectorised over leading batch dimensions ``(..., 4)``. `wrap_angle`, `sumo_angle_deg` and
`psi_from_sumo_angle` are `tprl_sumo.geometry`'s (re-exported here); `footprint_corners` is its oriented box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tprl_sumo.geometry import box_corners_array, psi_from_sumo_angle, wrap_angle
from tprl_sumo.geometry import sumo_angle_array as sumo_angle_deg

__all__ = [
    "VehicleParams",
    "wrap_angle",
    "step",
    "rollout",
    "rear_axle_to_centre",
    "centre_to_rear_axle",
    "rear_axle_to_front_bumper",
    "front_bumper_to_rear_axle",
    "sumo_angle_deg",
    "psi_from_sumo_angle",
    "footprint_corners",
    "footprint_circles",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and actuator limits of one car (defaults: the paper's ~1:8 model cars).

    ``rear_overhang`` defaults to ``(length - wheelbase) / 2`` (axles centred in the body); the front
    overhang is whatever remains of the length.
    """

    length: float = 0.5
    """Body length, bumper to bumper [m]."""
    width: float = 0.25
    """Body width [m]."""
    wheelbase: float = 0.33
    """Distance rear axle to front axle [m]."""
    rear_overhang: float | None = None
    """Rear bumper to rear axle [m]; ``None`` = ``(length - wheelbase) / 2``."""
    max_steer: float = 0.5
    """Largest front steering angle magnitude [rad]."""
    max_steer_rate: float = 1.5
    """Largest steering angle rate [rad/s]."""
    max_accel: float = 0.5
    """Largest (comfortable) acceleration [m/s^2]."""
    max_decel: float = 1.0
    """Largest comfortable deceleration, a positive number [m/s^2]; the MPC's lower bound is ``-max_decel``."""
    emergency_decel: float = 2.0
    """Full-braking deceleration used by the emergency brake, a positive number [m/s^2]."""
    max_speed: float = 1.0
    """Speed limit of the car itself [m/s]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "rear_overhang" and value is None:
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"VehicleParams.{f.name} must be a finite number, got {value!r}")
        if self.rear_overhang is None:
            object.__setattr__(self, "rear_overhang", (self.length - self.wheelbase) / 2.0)
        for name in ("length", "width", "wheelbase", "max_steer", "max_steer_rate", "max_accel",
                     "max_decel", "emergency_decel", "max_speed"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)!r}")
        if self.max_steer >= math.pi / 2:
            raise ValueError(f"VehicleParams.max_steer must be < pi/2 [rad], got {self.max_steer!r}")
        if self.rear_overhang < 0.0:  # type: ignore[operator]
            raise ValueError(f"VehicleParams.rear_overhang must be >= 0, got {self.rear_overhang!r}")
        if self.wheelbase + self.rear_overhang > self.length + 1e-12:  # type: ignore[operator]
            raise ValueError(
                f"VehicleParams.wheelbase + rear_overhang must fit in length={self.length!r}, "
                f"got wheelbase={self.wheelbase!r}, rear_overhang={self.rear_overhang!r}"
            )
        if self.emergency_decel < self.max_decel:
            raise ValueError(
                f"VehicleParams.emergency_decel must be >= max_decel={self.max_decel!r}, "
                f"got {self.emergency_decel!r}"
            )

    @property
    def front_overhang(self) -> float:
        """Front axle to front bumper [m]."""
        return self.length - self.wheelbase - float(self.rear_overhang)  # type: ignore[arg-type]

    @property
    def rear_axle_to_centre_dist(self) -> float:
        """Rear axle to body centre along the heading [m] (negative if the axle is ahead of the centre)."""
        return self.length / 2.0 - float(self.rear_overhang)  # type: ignore[arg-type]

    @property
    def rear_axle_to_front_dist(self) -> float:
        """Rear axle to front bumper along the heading [m] (SUMO positions are front bumpers)."""
        return self.length - float(self.rear_overhang)  # type: ignore[arg-type]

    @property
    def max_curvature(self) -> float:
        """Largest path curvature of the rear axle [1/m]."""
        return math.tan(self.max_steer) / self.wheelbase

    @property
    def min_turn_radius(self) -> float:
        """Smallest turning radius of the rear axle [m]."""
        return self.wheelbase / math.tan(self.max_steer)


def step(
    state: ArrayLike,
    accel: ArrayLike,
    steer: ArrayLike,
    dt: float,
    params: VehicleParams,
    *,
    clip_inputs: bool = True,
) -> FloatArray:
    """Advance the bicycle by ``dt`` [s] under constant ``accel`` [m/s^2] and ``steer`` [rad]; exact.

    With constant steering the rear axle moves on an arc of curvature ``tan(steer) / wheelbase`` whatever
    the speed profile, so only the distance travelled ``s`` depends on ``accel``; the pose follows in closed
    form (no integration error at any ``dt``). The car stops at ``v = 0`` instead of reversing.
    ``clip_inputs`` saturates steering to ``max_steer`` and acceleration to
    ``[-emergency_decel, max_accel]`` (what the car can physically do); the steering *rate* limit needs the
    previous input and is the controller's job.

    ``state`` has shape ``(..., 4)``; ``accel`` and ``steer`` broadcast against ``state[..., 0]``.
    """
    x = np.asarray(state, dtype=float)
    a = np.asarray(accel, dtype=float)
    d = np.asarray(steer, dtype=float)
    if clip_inputs:
        a = np.clip(a, -params.emergency_decel, params.max_accel)
        d = np.clip(d, -params.max_steer, params.max_steer)
    v0 = np.maximum(x[..., 3], 0.0)
    v1_free = v0 + a * dt
    stops = v1_free < 0.0
    # Distance travelled; when braking to a stop within dt, s = v0^2 / (2 |a|) and v1 = 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        s_stop = np.where(stops, v0 * v0 / np.where(stops, -2.0 * a, 1.0), 0.0)
    s = np.where(stops, s_stop, v0 * dt + 0.5 * a * dt * dt)
    v1 = np.where(stops, 0.0, v1_free)
    kappa = np.tan(d) / params.wheelbase
    half = 0.5 * kappa * s
    chord = s * np.sinc(half / np.pi)  # = 2 sin(half) / kappa, stable at kappa -> 0
    mid = x[..., 2] + half
    out = np.empty(np.broadcast_shapes(x.shape, np.shape(v1) + (4,)), dtype=float)
    out[..., 0] = x[..., 0] + chord * np.cos(mid)
    out[..., 1] = x[..., 1] + chord * np.sin(mid)
    out[..., 2] = x[..., 2] + 2.0 * half
    out[..., 3] = v1
    return out


def step_scalar(x: float, y: float, psi: float, v: float, accel: float, steer: float, dt: float,
                params: VehicleParams) -> tuple[float, float, float, float]:
    """`step` for one vehicle in plain Python floats (the per-step hot path: ~1 us instead of ~100 us)."""
    lo, hi = -params.emergency_decel, params.max_accel
    a = lo if lo > accel else accel  # min(max(accel, lo), hi) without the builtin calls
    a = hi if a > hi else a
    hi = params.max_steer
    lo = -hi
    d = lo if lo > steer else steer
    d = hi if d > hi else d
    v0 = v if v > 0.0 else 0.0
    v1 = v0 + a * dt
    if v1 < 0.0:
        s = v0 * v0 / (-2.0 * a)
        v1 = 0.0
    else:
        s = v0 * dt + 0.5 * a * dt * dt
    kappa = math.tan(d) / params.wheelbase
    half = 0.5 * kappa * s
    chord = s * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
    mid = psi + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), psi + 2.0 * half, v1


def rollout(
    state: ArrayLike,
    controls: ArrayLike,
    dt: float,
    params: VehicleParams,
    *,
    clip_inputs: bool = True,
) -> FloatArray:
    """States visited under a sequence of inputs, each held for ``dt`` [s].

    ``state`` ``(..., 4)``, ``controls`` ``(..., K, 2)`` of ``[a, delta]`` -> ``(..., K+1, 4)``, the first row
    being ``state`` itself. Headings are not wrapped (continuous along the rollout).
    """
    x = np.asarray(state, dtype=float)
    u = np.asarray(controls, dtype=float)
    if u.shape[-1] != 2 or u.ndim < 2:
        raise ValueError(f"controls must have shape (..., K, 2), got {u.shape!r}")
    k_steps = u.shape[-2]
    batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-2])
    out = np.empty(batch + (k_steps + 1, 4), dtype=float)
    out[..., 0, :] = x
    for k in range(k_steps):
        out[..., k + 1, :] = step(out[..., k, :], u[..., k, 0], u[..., k, 1], dt, params, clip_inputs=clip_inputs)
    return out


def _shift_along_heading(pose: ArrayLike, dist: float) -> FloatArray:
    """Copy of ``pose`` ``(..., >=3)`` with ``(x, y)`` moved ``dist`` [m] along its heading."""
    p = np.array(pose, dtype=float)  # copy
    if p.shape[-1] < 3:
        raise ValueError(f"pose must have shape (..., k>=3) with [x, y, psi, ...], got {p.shape!r}")
    psi = p[..., 2]
    p[..., 0] += dist * np.cos(psi)
    p[..., 1] += dist * np.sin(psi)
    return p


def rear_axle_to_centre(pose: ArrayLike, params: VehicleParams) -> FloatArray:
    """Body-centre pose from a rear-axle pose ``(..., >=3)`` ``[x, y, psi, ...]``; other columns copied."""
    return _shift_along_heading(pose, params.rear_axle_to_centre_dist)


def centre_to_rear_axle(pose: ArrayLike, params: VehicleParams) -> FloatArray:
    """Rear-axle pose from a body-centre pose (inverse of :func:`rear_axle_to_centre`)."""
    return _shift_along_heading(pose, -params.rear_axle_to_centre_dist)


def rear_axle_to_front_bumper(pose: ArrayLike, params: VehicleParams) -> FloatArray:
    """Front-bumper-centre pose (what SUMO's ``moveToXY`` and ``getPosition`` use) from a rear-axle pose."""
    return _shift_along_heading(pose, params.rear_axle_to_front_dist)


def front_bumper_to_rear_axle(pose: ArrayLike, params: VehicleParams) -> FloatArray:
    """Rear-axle pose from a front-bumper-centre pose (inverse of :func:`rear_axle_to_front_bumper`)."""
    return _shift_along_heading(pose, -params.rear_axle_to_front_dist)


def footprint_corners(state: ArrayLike, params: VehicleParams) -> FloatArray:
    """Corners of the oriented body box ``(..., 4, 2)`` [m] from rear-axle poses ``(..., >=3)``.

    Order: rear-right, front-right, front-left, rear-left (counter-clockwise, as shapely expects for a
    positively oriented polygon).
    """
    p = np.asarray(state, dtype=float)
    return box_corners_array(p[..., 0], p[..., 1], p[..., 2], params.length, params.width,
                             back=float(params.rear_overhang))  # type: ignore[arg-type]


def footprint_circles(state: ArrayLike, params: VehicleParams, n: int = 3) -> tuple[FloatArray, float]:
    """``n`` equal circles covering the body box, for cheap collision tests.

    The box is cut into ``n`` slices of length ``length / n``; each circle circumscribes one slice, so the
    union covers the box exactly (conservative by at most ``radius - width / 2``).
    Returns ``(centres (..., n, 2) [m], radius [m])``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    p = np.asarray(state, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    seg = params.length / n
    lon = -float(params.rear_overhang) + seg * (np.arange(n) + 0.5)  # type: ignore[arg-type]
    centres = np.empty(p.shape[:-1] + (n, 2), dtype=float)
    centres[..., 0] = p[..., 0, None] + c[..., None] * lon
    centres[..., 1] = p[..., 1, None] + s[..., None] * lon
    radius = math.hypot(seg / 2.0, params.width / 2.0)
    return centres, radius
