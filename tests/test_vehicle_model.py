"""Kinematic bicycle, pose conversions, SUMO angles and footprints (tprl_sumo.planning.vehicle)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tprl_sumo.planning.vehicle import (
    VehicleParams,
    centre_to_rear_axle,
    footprint_circles,
    footprint_corners,
    front_bumper_to_rear_axle,
    psi_from_sumo_angle,
    rear_axle_to_centre,
    rear_axle_to_front_bumper,
    rollout,
    step,
    sumo_angle_deg,
    wrap_angle,
)

P = VehicleParams()
finite = st.floats(-50.0, 50.0, allow_nan=False)
angles = st.floats(-10.0, 10.0, allow_nan=False)


def _rk4(x: np.ndarray, a: float, d: float, dt: float, n: int) -> np.ndarray:
    """Fine RK4 of the continuous bicycle ODE (no stop clamp: used only while v stays > 0)."""

    def f(s: np.ndarray) -> np.ndarray:
        return np.array([s[3] * math.cos(s[2]), s[3] * math.sin(s[2]), s[3] * math.tan(d) / P.wheelbase, a])

    h = dt / n
    y = np.array(x, dtype=float)
    for _ in range(n):
        k1 = f(y)
        k2 = f(y + 0.5 * h * k1)
        k3 = f(y + 0.5 * h * k2)
        k4 = f(y + h * k3)
        y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


# ---------------------------------------------------------------- parameters

def test_default_params_are_the_model_car() -> None:
    assert (P.length, P.width, P.wheelbase) == (0.5, 0.25, 0.33)
    assert P.rear_overhang == pytest.approx(0.085)
    assert P.front_overhang == pytest.approx(0.085)
    assert P.rear_axle_to_front_dist == pytest.approx(0.415)
    assert P.min_turn_radius == pytest.approx(0.33 / math.tan(0.5))
    assert P.max_curvature == pytest.approx(1.0 / P.min_turn_radius)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(length=0.0), "length"),
        (dict(width=-1.0), "width"),
        (dict(wheelbase=float("nan")), "wheelbase"),
        (dict(max_steer=2.0), "max_steer"),
        (dict(max_steer_rate=0.0), "max_steer_rate"),
        (dict(max_accel=-0.1), "max_accel"),
        (dict(max_decel=0.0), "max_decel"),
        (dict(emergency_decel=0.5), "emergency_decel"),
        (dict(max_speed=0.0), "max_speed"),
        (dict(rear_overhang=-0.01), "rear_overhang"),
        (dict(rear_overhang=0.3), "rear_overhang"),
        (dict(length="long"), "length"),
    ],
)
def test_params_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        VehicleParams(**kwargs)


def test_params_frozen() -> None:
    with pytest.raises(AttributeError):
        P.length = 1.0  # type: ignore[misc]


# ---------------------------------------------------------------- dynamics

def test_straight_line() -> None:
    x = step([1.0, 2.0, 0.0, 0.5], 0.0, 0.0, 0.4, P)
    np.testing.assert_allclose(x, [1.2, 2.0, 0.0, 0.5], atol=1e-15)
    # heading 90 deg: moves along +y
    x = step([0.0, 0.0, math.pi / 2, 0.5], 0.2, 0.0, 1.0, P)
    np.testing.assert_allclose(x, [0.0, 0.6, math.pi / 2, 0.7], atol=1e-12)


@pytest.mark.parametrize("delta", [0.05, 0.2, -0.3, 0.5])
def test_constant_steer_drives_circle_of_radius_wheelbase_over_tan(delta: float) -> None:
    radius = P.wheelbase / math.tan(abs(delta))
    x0 = np.array([0.3, -0.2, 0.7, 0.4])
    traj = rollout(x0, np.tile([0.0, delta], (300, 1)), 0.05, P)
    side = math.copysign(1.0, delta)  # centre on the left for a left turn (delta > 0)
    centre = x0[:2] + side * radius * np.array([-math.sin(x0[2]), math.cos(x0[2])])
    dist = np.hypot(*(traj[:, :2] - centre).T)
    np.testing.assert_allclose(dist, radius, rtol=1e-10)
    # yaw rate v tan(delta) / L
    np.testing.assert_allclose(np.diff(traj[:, 2]), 0.4 * math.tan(delta) / P.wheelbase * 0.05, rtol=1e-10)


@given(
    psi=angles,
    v=st.floats(0.05, 1.0),
    a=st.floats(-0.04, 0.5),
    d=st.floats(-0.5, 0.5),
)
@settings(max_examples=30, deadline=None)
def test_step_is_exact_for_constant_inputs(psi: float, v: float, a: float, d: float) -> None:
    dt = 1.0  # long step: any integration error would show; a >= -0.04 keeps v > 0 throughout
    x0 = np.array([0.1, -0.3, psi, v])
    np.testing.assert_allclose(step(x0, a, d, dt, P), _rk4(x0, a, d, dt, 400), atol=1e-9)


def test_braking_stops_and_never_reverses() -> None:
    x = step([0.0, 0.0, 0.0, 0.5], -1.0, 0.0, 2.0, P)
    # stops after 0.5 s having travelled v^2 / (2 a) = 0.125 m, then stays
    np.testing.assert_allclose(x, [0.125, 0.0, 0.0, 0.0], atol=1e-12)
    x = step(x, -1.0, 0.3, 1.0, P)
    np.testing.assert_allclose(x, [0.125, 0.0, 0.0, 0.0], atol=1e-12)
    # negative speed input is treated as standing still
    assert step([0.0, 0.0, 0.0, -0.2], 0.0, 0.0, 1.0, P)[3] == 0.0


def test_inputs_are_saturated_to_physical_limits() -> None:
    x0 = np.array([0.0, 0.0, 0.0, 0.5])
    np.testing.assert_allclose(step(x0, 9.0, 9.0, 0.1, P), step(x0, P.max_accel, P.max_steer, 0.1, P))
    np.testing.assert_allclose(step(x0, -9.0, -9.0, 0.1, P), step(x0, -P.emergency_decel, -P.max_steer, 0.1, P))
    unclipped = step(x0, 9.0, 0.0, 0.1, P, clip_inputs=False)
    assert unclipped[3] == pytest.approx(1.4)


def test_step_is_vectorised() -> None:
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.normal(size=(7, 2)), rng.uniform(-3, 3, 7), rng.uniform(0, 1, 7)])
    a = rng.uniform(-1, 0.5, 7)
    d = rng.uniform(-0.5, 0.5, 7)
    batch = step(states, a, d, 0.1, P)
    assert batch.shape == (7, 4)
    for i in range(7):
        np.testing.assert_allclose(batch[i], step(states[i], a[i], d[i], 0.1, P))
    # a (2, 3, 4) batch with scalar inputs
    assert step(np.zeros((2, 3, 4)), 0.1, 0.1, 0.1, P).shape == (2, 3, 4)


def test_rollout_shapes_and_consistency() -> None:
    x0 = np.array([0.0, 0.0, 3.0, 0.5])
    u = np.array([[0.1, 0.2], [0.0, -0.1], [-0.5, 0.0]])
    traj = rollout(x0, u, 0.1, P)
    assert traj.shape == (4, 4)
    np.testing.assert_array_equal(traj[0], x0)
    np.testing.assert_allclose(traj[2], step(step(x0, 0.1, 0.2, 0.1, P), 0.0, -0.1, 0.1, P))
    # batched initial states
    assert rollout(np.zeros((5, 4)), u, 0.1, P).shape == (5, 4, 4)
    with pytest.raises(ValueError, match="controls"):
        rollout(x0, np.zeros(3), 0.1, P)


# ---------------------------------------------------------------- conversions

@given(x=finite, y=finite, psi=angles, v=st.floats(0, 1))
@settings(max_examples=40, deadline=None)
def test_conversions_round_trip(x: float, y: float, psi: float, v: float) -> None:
    pose = np.array([x, y, psi, v])
    np.testing.assert_allclose(centre_to_rear_axle(rear_axle_to_centre(pose, P), P), pose, atol=1e-9)
    np.testing.assert_allclose(front_bumper_to_rear_axle(rear_axle_to_front_bumper(pose, P), P), pose, atol=1e-9)
    front = rear_axle_to_front_bumper(pose, P)
    centre = rear_axle_to_centre(pose, P)
    assert math.hypot(*(front[:2] - pose[:2])) == pytest.approx(P.length - P.rear_overhang)
    assert math.hypot(*(centre[:2] - pose[:2])) == pytest.approx(P.length / 2 - P.rear_overhang)
    assert front[2] == psi and front[3] == v  # heading and speed untouched


def test_conversion_geometry_and_batches() -> None:
    pose = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, math.pi / 2]])
    np.testing.assert_allclose(rear_axle_to_front_bumper(pose, P), [[0.415, 0, 0], [1.0, 1.415, math.pi / 2]],
                               atol=1e-12)
    np.testing.assert_allclose(rear_axle_to_centre(pose, P)[0], [0.165, 0, 0], atol=1e-12)
    src = pose.copy()
    rear_axle_to_centre(pose, P)
    np.testing.assert_array_equal(pose, src)  # inputs not modified
    with pytest.raises(ValueError):
        rear_axle_to_centre(np.zeros(2), P)


@pytest.mark.parametrize(
    "psi, angle",
    [(0.0, 90.0), (math.pi / 2, 0.0), (math.pi, 270.0), (-math.pi / 2, 180.0), (math.pi / 4, 45.0),
     (-math.pi, 270.0), (2 * math.pi, 90.0), (3 * math.pi / 4, 315.0)],
)
def test_sumo_angle(psi: float, angle: float) -> None:
    assert sumo_angle_deg(psi) == pytest.approx(angle)
    assert wrap_angle(psi_from_sumo_angle(angle) - psi) == pytest.approx(0.0, abs=1e-12)


@given(psi=angles)
@settings(max_examples=40, deadline=None)
def test_sumo_angle_range_and_round_trip(psi: float) -> None:
    deg = sumo_angle_deg(psi)
    assert 0.0 <= deg < 360.0
    back = psi_from_sumo_angle(deg)
    assert -math.pi <= back < math.pi
    assert abs(wrap_angle(back - psi)) < 1e-9


def test_sumo_angle_vectorised() -> None:
    out = sumo_angle_deg(np.array([0.0, math.pi / 2, -1e-17]))
    np.testing.assert_allclose(out, [90.0, 0.0, 90.0])
    assert np.all(out < 360.0)


# ---------------------------------------------------------------- footprint

def _polygon_area(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_footprint_corners_axis_aligned() -> None:
    c = footprint_corners(np.array([0.0, 0.0, 0.0, 0.5]), P)
    np.testing.assert_allclose(c, [[-0.085, -0.125], [0.415, -0.125], [0.415, 0.125], [-0.085, 0.125]], atol=1e-12)


@given(x=finite, y=finite, psi=angles)
@settings(max_examples=30, deadline=None)
def test_footprint_corners_rotated_box(x: float, y: float, psi: float) -> None:
    c = footprint_corners(np.array([x, y, psi]), P)
    assert _polygon_area(c) == pytest.approx(P.length * P.width)  # positive: counter-clockwise
    centre = rear_axle_to_centre(np.array([x, y, psi]), P)[:2]
    np.testing.assert_allclose(c.mean(axis=0), centre, atol=1e-9)
    np.testing.assert_allclose(np.hypot(*(c[1] - c[0])), P.length)
    np.testing.assert_allclose(np.hypot(*(c[2] - c[1])), P.width)


def test_footprint_batch_shapes() -> None:
    states = np.zeros((3, 5, 4))
    assert footprint_corners(states, P).shape == (3, 5, 4, 2)
    centres, r = footprint_circles(states, P, n=4)
    assert centres.shape == (3, 5, 4, 2) and r > 0
    with pytest.raises(ValueError):
        footprint_circles(states, P, n=0)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_footprint_circles_cover_the_box(n: int) -> None:
    state = np.array([0.4, -0.2, 0.9, 0.5])
    centres, r = footprint_circles(state, P, n=n)
    # dense grid over the box in body coordinates, mapped to the world
    lon = np.linspace(-P.rear_overhang, P.rear_axle_to_front_dist, 51)
    lat = np.linspace(-P.width / 2, P.width / 2, 21)
    gl, gw = np.meshgrid(lon, lat)
    c, s = math.cos(state[2]), math.sin(state[2])
    pts = np.column_stack([state[0] + c * gl.ravel() - s * gw.ravel(), state[1] + s * gl.ravel() + c * gw.ravel()])
    d = np.min(np.hypot(pts[:, None, 0] - centres[None, :, 0], pts[:, None, 1] - centres[None, :, 1]), axis=1)
    assert np.all(d <= r + 1e-9)
    # and not grossly conservative: the circles reach at most radius - width/2 beyond the box sides
    assert r == pytest.approx(math.hypot(P.length / (2 * n), P.width / 2))
