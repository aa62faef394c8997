"""tprl_sumo.geometry: oriented boxes, SUMO angles, bumper/centre, the quintic lane-change profile, the safe gap."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from tprl_sumo import geometry as geo
from tprl_sumo.geometry import (
    box_corners,
    box_corners_array,
    centre_from_bumper,
    front_bumper,
    psi_from_sumo_angle,
    quintic_step,
    quintic_step_slope,
    safe_distance,
    sumo_angle,
    sumo_angle_array,
    wrap_angle,
)


def _area(c: np.ndarray) -> float:
    """Signed shoelace area of a polygon (n, 2): positive when counter-clockwise."""
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_is_a_leaf_module() -> None:
    """geometry imports only numpy and the standard library, nothing from tprl_sumo."""
    tree = ast.parse(Path(geo.__file__).read_text(encoding="utf-8"))
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert mods <= {"__future__", "math", "numpy"}, mods


# ------------------------------------------------------------------------------------------------ boxes
def test_box_corners_of_a_known_box() -> None:
    """A 4 x 2 m box centred at (1, 2): axis-aligned, then turned by 90 deg to the left."""
    np.testing.assert_allclose(box_corners(1.0, 2.0, 0.0, 4.0, 2.0), [[-1, 1], [3, 1], [3, 3], [-1, 3]], atol=1e-12)
    np.testing.assert_allclose(box_corners(1.0, 2.0, math.pi / 2, 4.0, 2.0), [[2, 0], [2, 4], [0, 4], [0, 0]],
                               atol=1e-12)
    # reference point 1 m ahead of the rear edge (e.g. a rear axle): the box reaches 3 m forward
    np.testing.assert_allclose(box_corners(0.0, 0.0, 0.0, 4.0, 2.0, back=1.0), [[-1, -1], [3, -1], [3, 1], [-1, 1]],
                               atol=1e-12)


@pytest.mark.parametrize("psi", [-3.0, -1.0, 0.3, 2.0, 7.0])
def test_box_corners_are_counter_clockwise_with_the_box_area(psi: float) -> None:
    c = box_corners(0.4, -0.7, psi, 0.5, 0.25)
    assert c.shape == (4, 2)
    assert _area(c) == pytest.approx(0.5 * 0.25)
    np.testing.assert_allclose(c.mean(axis=0), [0.4, -0.7], atol=1e-12)  # centred by default
    np.testing.assert_allclose(np.hypot(*(c[1] - c[0])), 0.5)  # rear-right -> front-right: the length
    front_mid = 0.5 * (c[1] + c[2])
    np.testing.assert_allclose(front_mid, front_bumper(0.4, -0.7, psi, 0.5), atol=1e-12)


def test_box_corners_array_matches_the_scalar_form_and_broadcasts() -> None:
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-50, 50, (3, 5)), rng.uniform(-50, 50, (3, 5))
    psi = rng.uniform(-10, 10, (3, 5))
    out = box_corners_array(x, y, psi, 0.5, 0.25, back=0.085)
    assert out.shape == (3, 5, 4, 2)
    for i in range(3):
        for j in range(5):
            np.testing.assert_allclose(out[i, j], box_corners(x[i, j], y[i, j], psi[i, j], 0.5, 0.25, back=0.085),
                                       rtol=0, atol=1e-12)
    assert box_corners_array(0.0, 0.0, np.zeros(7), 1.0, 1.0).shape == (7, 4, 2)  # scalar x, y broadcast


# ----------------------------------------------------------------------------------------------- angles
@pytest.mark.parametrize(("psi", "deg"), [(0.0, 90.0), (math.pi / 2, 0.0), (math.pi, 270.0), (-math.pi / 2, 180.0),
                                          (math.pi / 4, 45.0), (3 * math.pi / 4, 315.0)])
def test_sumo_angle_known_values(psi: float, deg: float) -> None:
    assert sumo_angle(psi) == pytest.approx(deg, abs=1e-12)
    assert sumo_angle_array(psi) == pytest.approx(deg, abs=1e-12)
    assert psi_from_sumo_angle(deg) == pytest.approx(wrap_angle(psi), abs=1e-12)


def test_sumo_angle_wraps_into_0_360() -> None:
    # headings that went round several times (our integrated heading is not wrapped)
    for k in (-7, -1, 1, 3, 40):
        for psi in (0.0, 0.2, math.pi / 2 + 0.1, -2.5):
            a = sumo_angle(psi + 2 * math.pi * k)
            assert 0.0 <= a < 360.0
            assert (a - sumo_angle(psi) + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-9)
    # just left of north: 90 - 90.00000000000001 = -1.4e-14, and -1.4e-14 % 360 rounds up to exactly 360.0
    north_left = math.nextafter(math.pi / 2, 4.0)
    assert (90.0 - math.degrees(north_left)) % 360.0 == 360.0
    assert sumo_angle(north_left) == 0.0 and sumo_angle_array(north_left) == 0.0


def test_sumo_angle_scalar_and_array_agree_and_round_trip() -> None:
    psi = np.concatenate([np.linspace(-20.0, 20.0, 2001), [math.pi, -math.pi, 0.0]])
    deg = sumo_angle_array(psi)
    assert deg.shape == psi.shape and np.all((deg >= 0.0) & (deg < 360.0))
    np.testing.assert_array_equal(deg, [sumo_angle(float(p)) for p in psi])
    back = psi_from_sumo_angle(deg)
    assert np.all((back >= -math.pi) & (back < math.pi))
    np.testing.assert_allclose(wrap_angle(back - psi), 0.0, atol=1e-9)


def test_wrap_angle() -> None:
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)  # [-pi, pi): pi maps to -pi
    assert wrap_angle(3 * math.pi + 0.5) == pytest.approx(-math.pi + 0.5)
    assert wrap_angle(-0.25) == pytest.approx(-0.25)
    assert isinstance(wrap_angle(1.0), float)
    np.testing.assert_allclose(wrap_angle(np.array([2 * math.pi, -7.0])), [0.0, -7.0 + 2 * math.pi], atol=1e-12)


def test_front_bumper_and_back() -> None:
    assert front_bumper(1.0, 2.0, 0.0, 0.5) == pytest.approx((1.25, 2.0))
    assert front_bumper(1.0, 2.0, math.pi / 2, 0.5) == pytest.approx((1.0, 2.25))
    assert front_bumper(0.0, 0.0, math.pi, 4.0) == pytest.approx((-2.0, 0.0))
    for psi in (-2.0, 0.7, 9.0):
        fx, fy = front_bumper(0.3, -0.4, psi, 0.5)
        assert math.hypot(fx - 0.3, fy + 0.4) == pytest.approx(0.25)
        assert centre_from_bumper(fx, fy, psi, 0.5) == pytest.approx((0.3, -0.4), abs=1e-12)


# ------------------------------------------------------------------------------------------ lane change
def test_quintic_step_endpoints_and_symmetry() -> None:
    assert quintic_step(0.0) == 0.0 and quintic_step(1.0) == 1.0
    assert quintic_step(0.5) == pytest.approx(0.5)
    assert quintic_step(0.25) == pytest.approx(10 / 64 - 15 / 256 + 6 / 1024)  # 0.103515625
    assert quintic_step(0.3) + quintic_step(0.7) == pytest.approx(1.0)  # point-symmetric about (0.5, 0.5)
    assert quintic_step_slope(0.0) == 0.0 and quintic_step_slope(1.0) == 0.0
    assert quintic_step_slope(0.5) == pytest.approx(1.875)  # steepest in the middle: 30 / 16
    assert isinstance(quintic_step(0.3), float)  # floats stay floats (no numpy on scalar paths)


def test_quintic_step_slope_is_the_derivative_and_the_curve_is_monotone() -> None:
    u = np.linspace(0.0, 1.0, 1001)
    q = quintic_step(u)
    assert np.all(np.diff(q) > 0.0)
    h = 1e-6
    inner = u[1:-1]
    fd = (quintic_step(inner + h) - quintic_step(inner - h)) / (2 * h)
    np.testing.assert_allclose(quintic_step_slope(inner), fd, atol=1e-8)
    # zero curvature at both ends: the slope's own slope vanishes there
    for end in (0.0, 1.0):
        d2 = (quintic_step_slope(end + h) - quintic_step_slope(end - h)) / (2 * h)
        assert abs(d2) < 1e-4
    assert abs((quintic_step_slope(0.25 + h) - quintic_step_slope(0.25 - h)) / (2 * h) - 5.625) < 1e-5  # 60u(1-u)(1-2u)


# ------------------------------------------------------------------------------------------------- gap
def test_safe_distance_against_hand_computed_values() -> None:
    # 1.0 m/s behind 0.5 m/s, 0.5 s reaction, follower 2 m/s^2, leader 1 m/s^2, 0.2 m standstill:
    # 1.0 * 0.5 + 1.0 / 4 - 0.25 / 2 + 0.2 = 0.5 + 0.25 - 0.125 + 0.2
    assert safe_distance(1.0, 0.5, 0.5, 2.0, 1.0, 0.2) == pytest.approx(0.825, abs=1e-12)
    # the labels' worked example: 0.556 m/s behind 0.278 m/s, t_r 0.3 s, b_f 1, b_l 2, 0.1 m
    assert safe_distance(0.556, 0.278, 0.3, 1.0, 2.0, 0.1) == pytest.approx(0.1668 + 0.154568 - 0.019321 + 0.1,
                                                                           abs=1e-9)
    # a much faster leader never asks for less than the standstill gap
    assert safe_distance(0.2, 2.0, 0.3, 1.0, 1.0, 0.1) == 0.1
    assert safe_distance(0.0, 0.0, 0.3, 1.0, 1.0, 0.0) == 0.0


def test_the_emergency_brake_uses_the_safe_distance() -> None:
    """With the TTC trigger off, the brake's 'cannot stop' check fires exactly below safe_distance."""
    from tprl_sumo.planning.safety import EmergencyBrake, EmergencyBrakeConfig, Neighbour
    from tprl_sumo.rules import labels

    assert labels.safe_distance is safe_distance
    brake = EmergencyBrake(EmergencyBrakeConfig(ttc=0.0, min_gap=0.05, other_decel=2.0))
    v_ego, v_lead, dt, decel = 0.9, 0.3, 0.02, 2.0
    need = safe_distance(v_ego, v_lead, dt, decel, 2.0, 0.05)
    assert need == pytest.approx(0.9 * 0.02 + 0.81 / 4 - 0.09 / 4 + 0.05)
    for gap, fires in ((need - 1e-6, True), (need + 1e-6, False)):
        lead = Neighbour("lead", gap + 0.5, 0.0, v_lead, 0.5, 0.25)  # centre distance = gap + both half lengths
        why = brake.threat(v_ego, decel, 0.5, 0.25, 0.0, 0.0, [lead], dt)
        assert bool(why) is fires and (not fires or why.startswith("cannot stop")), (gap, why)
