"""LTV-MPC tracker, references and the closed loop (tprl_sumo.planning.mpc).

Tracking bounds: lanes are 0.5 m wide and the car 0.25 m, so a centred car has 0.125 m to each lane edge.
We require the rear axle to stay within 1 cm of the reference path (8 % of that margin) when starting on
it; the controller achieves ~1-3 mm (see ``tprl_sumo.bench.mpc``), the bound leaves room for solver tolerance and
platform differences without letting a real regression (wrong sign, stale linearisation, broken index map:
those give decimetres) through. No timing assertions here: timing lives in ``tprl_sumo.bench.mpc``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from tprl_sumo.bench import mpc as mpc_bench
from tprl_sumo.bench.mpc import bench_mpc
from tprl_sumo.planning.mpc import (
    MPCConfig,
    MPCSolution,
    MPCTracker,
    reference_from_path,
    reference_from_trajectory,
)
from tprl_sumo.planning.vehicle import VehicleParams, rollout, step, wrap_angle
from tprl_sumo.sim.frenet import FrenetFrame

P = VehicleParams()
CFG = MPCConfig()
H, DT, SIM_DT = CFG.horizon, CFG.dt, 0.02
TOL = 1e-9  # constraint slack accepted on the applied inputs (they are clipped, so this is rounding only)

Reference = Callable[[float, np.ndarray], np.ndarray]


def closed_loop(tracker: MPCTracker, reference: Reference, x0: np.ndarray, duration: float,
                path: FrenetFrame | None = None, prev_steer: float = 0.0) -> dict[str, np.ndarray]:
    """Exact simulation at 0.02 s, MPC every control period, heading wrapped as SUMO would hand it over."""
    every = int(round(tracker.config.period / SIM_DT))
    x = np.array(x0, dtype=float)
    steer, accel = prev_steer, 0.0
    applied, prevs, lat, xs, statuses, pred_v = [], [], [], [], [], []
    for i in range(int(round(duration / SIM_DT))):
        if i % every == 0:
            meas = x.copy()
            meas[2] = wrap_angle(meas[2])
            sol = tracker.solve(meas, reference(i * SIM_DT, meas), steer)
            prevs.append(steer)
            accel, steer = sol.accel, sol.steer
            applied.append((accel, steer))
            statuses.append(sol.status)
            pred_v.append(sol.states[:, 3].min())
        x = step(x, accel, steer, SIM_DT, P)
        xs.append(x.copy())
        if path is not None:
            lat.append(path.project(x[0], x[1], extend=True)[1])
    return {"u": np.array(applied), "prev": np.array(prevs), "lat": np.abs(np.array(lat)), "x": np.array(xs),
            "status": np.array(statuses), "pred_v": np.array(pred_v)}


def assert_constraints(run: dict[str, np.ndarray], period: float = DT) -> None:
    a, d = run["u"][:, 0], run["u"][:, 1]
    assert np.all(np.abs(d) <= P.max_steer + TOL)
    assert np.all(np.abs(d - run["prev"]) <= P.max_steer_rate * period + TOL)
    assert np.all(a >= -P.max_decel - TOL) and np.all(a <= P.max_accel + TOL)
    assert np.all(run["x"][:, 3] >= 0.0)
    assert np.all(run["pred_v"] >= 0.0)


def lane_keeping(path: FrenetFrame, speed: float) -> Reference:
    return lambda t, x: reference_from_path(path, path.project(x[0], x[1], extend=True)[0], speed, DT, H)


# ---------------------------------------------------------------- configuration

@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(horizon=1), "horizon"), (dict(dt=0.0), "dt"), (dict(control_period=-0.1), "control_period"),
     (dict(w_lat=-1.0), "w_lat"), (dict(w_accel=0.0), "w_accel"), (dict(eps_abs=0.0), "eps_abs"),
     (dict(max_iter=0), "max_iter"), (dict(time_limit=-1.0), "time_limit")],
)
def test_config_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        MPCConfig(**kwargs)


def test_solution_fields_and_shapes() -> None:
    tracker = MPCTracker(P)
    line = FrenetFrame([[0.0, 0.0], [10.0, 0.0]])
    sol = tracker.solve([0.0, 0.02, 0.0, 0.5], reference_from_path(line, 0.0, 0.5, DT, H), 0.0)
    assert isinstance(sol, MPCSolution) and sol.ok
    assert sol.status == "solved"
    assert sol.inputs.shape == (H, 2) and sol.states.shape == (H + 1, 4)
    assert (sol.accel, sol.steer) == (sol.inputs[0, 0], sol.inputs[0, 1])
    assert sol.iterations > 0 and sol.solve_ms > 0.0
    np.testing.assert_array_equal(sol.states[0], [0.0, 0.02, 0.0, 0.5])
    assert sol.steer < 0.0  # left of a +x line: steer right


def test_wrong_shapes_raise() -> None:
    tracker = MPCTracker(P)
    with pytest.raises(ValueError, match="reference"):
        tracker.solve([0, 0, 0, 0.5], np.zeros((H, 4)), 0.0)
    with pytest.raises(ValueError, match="state"):
        tracker.solve([0, 0, 0], np.zeros((H + 1, 4)), 0.0)


# ---------------------------------------------------------------- model inside the QP

def test_linearisation_matches_finite_differences_of_step() -> None:
    tracker = MPCTracker(P)
    rng = np.random.default_rng(3)
    xs = np.column_stack([rng.normal(size=(H, 2)), rng.uniform(-4, 4, H), rng.uniform(0.1, 1.0, H)])
    us = np.column_stack([rng.uniform(-0.5, 0.5, H), rng.uniform(-0.5, 0.5, H)])
    jac, nxt = tracker._linearise(xs, us)
    np.testing.assert_allclose(nxt, step(xs, us[:, 0], us[:, 1], DT, P, clip_inputs=False), atol=1e-12)
    eps = 1e-6
    for e, (i, kind, j) in enumerate(tracker._jac_pattern):
        xp, xm, up, um = xs.copy(), xs.copy(), us.copy(), us.copy()
        if kind == "x":
            xp[:, j] += eps
            xm[:, j] -= eps
        else:
            up[:, j] += eps
            um[:, j] -= eps
        fd = (step(xp, up[:, 0], up[:, 1], DT, P, clip_inputs=False)
              - step(xm, um[:, 0], um[:, 1], DT, P, clip_inputs=False))[:, i] / (2 * eps)
        np.testing.assert_allclose(jac[:, e], fd, atol=1e-7, err_msg=f"entry {(i, kind, j)}")


def test_prediction_matches_nonlinear_rollout() -> None:
    """The QP's predicted states (through the index-mapped A) agree with simulating its own inputs."""
    t, traj = mpc_bench.lane_change_trajectory(0.5, 3.0, 0.556)
    tracker = MPCTracker(P)
    x = traj[0].copy()
    steer = 0.0
    for k in range(30):  # include warm-started calls linearised about the shifted previous solution
        ref = reference_from_trajectory(t, traj, k * DT, DT, H)
        sol = tracker.solve(x, ref, steer)
        sim = rollout(x, sol.inputs, DT, P)
        assert np.max(np.abs(sim[:, :2] - sol.states[:, :2])) < 2e-3
        assert np.max(np.abs(sim[:, 2] - sol.states[:, 2])) < 5e-3
        x = sim[1]
        steer = sol.steer


# ---------------------------------------------------------------- references

def test_reference_from_trajectory_interpolates_and_extrapolates() -> None:
    t = np.array([0.0, 1.0, 2.0])
    traj = np.array([[0.0, 0.0, 0.0, 0.5], [0.5, 0.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.5]])
    ref = reference_from_trajectory(t, traj, 1.5, 0.1, 10)
    np.testing.assert_allclose(ref[:, 0], 0.75 + 0.05 * np.arange(11))  # beyond t=2: along heading at 0.5 m/s
    np.testing.assert_allclose(ref[:, 1:], np.tile([0.0, 0.0, 0.5], (11, 1)))
    before = reference_from_trajectory(t, traj, -1.0, 0.1, 5)
    np.testing.assert_allclose(before[:, 0], 0.0)  # before the start: first sample held
    stopped = traj.copy()
    stopped[-1, 3] = 0.0
    np.testing.assert_allclose(reference_from_trajectory(t, stopped, 3.0, 0.1, 5)[:, 0], 1.0)  # holds still


def test_reference_from_trajectory_heading_across_pi() -> None:
    t = np.array([0.0, 1.0])
    traj = np.array([[0.0, 0.0, math.pi - 0.1, 0.5], [-0.5, 0.0, -math.pi + 0.1, 0.5]])
    ref = reference_from_trajectory(t, traj, 0.0, 0.1, 10)
    np.testing.assert_allclose(np.diff(ref[:, 2]), 0.02, atol=1e-12)  # the short way, continuous
    assert ref[5, 2] == pytest.approx(math.pi)


def test_reference_from_path_on_a_circle() -> None:
    radius = 2.5
    ang = np.linspace(0.0, math.pi, 400)
    path = FrenetFrame(np.column_stack([radius * np.sin(ang), radius * (1 - np.cos(ang))]))
    ref = reference_from_path(path, 0.5, 0.556, DT, H)
    np.testing.assert_allclose(np.hypot(ref[:, 0], ref[:, 1] - radius), radius, atol=1e-4)
    np.testing.assert_allclose(ref[:, 2], (0.5 + 0.0556 * np.arange(H + 1)) / radius, atol=1e-4)  # tangent
    np.testing.assert_allclose(ref[:, 3], 0.556)
    np.testing.assert_array_equal(reference_from_path(path.points, 0.5, 0.556, DT, H), ref)  # raw (n, 2) points
    # per-knot speed profile: positions advance by its trapezoidal integral
    speeds = np.linspace(0.5, 0.0, H + 1)
    ref2 = reference_from_path(path, 0.0, speeds, DT, H)
    s = path.project(ref2[:, 0], ref2[:, 1])[0]
    np.testing.assert_allclose(s[-1], 0.5 * 0.5 * H * DT, atol=1e-3)


def test_frame_projection_signs_and_extension() -> None:
    path = FrenetFrame([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 1.0]])  # repeated point dropped
    assert path.length == pytest.approx(1.0 + math.sqrt(2))
    s, d = path.project(0.5, 0.2)
    assert (s, d) == (pytest.approx(0.5), pytest.approx(0.2))  # + = left
    s, d = path.project(-1.0, -0.1, extend=True)
    assert (s, d) == (pytest.approx(-1.0), pytest.approx(-0.1))  # before the start: straight extension
    s, d = path.project(3.0, 2.0, extend=True)
    assert (s, d) == (pytest.approx(1.0 + 2.0 * math.sqrt(2)), pytest.approx(0.0))  # past the end likewise
    assert path.project(-1.0, -0.1)[0] == 0.0  # without extend: clipped to the line, as before
    s_arr, d_arr = path.project(np.array([0.5, 0.2]), np.array([0.2, -0.3]))
    assert s_arr.shape == (2,) and d_arr[1] == pytest.approx(-0.3)
    np.testing.assert_allclose(path.poses(-1.0, extend=True), [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(path.poses(-1.0), [0.0, 0.0, 0.0])  # clipped without extend


def test_frame_poses_match_pose_at_and_interpolate_heading() -> None:
    """`poses` is the vectorised `pose_at`: the heading blends between segment tangents (midpoint to midpoint)."""
    ang = np.linspace(0.0, 1.5 * math.pi, 60)
    for closed in (False, True):
        frame = FrenetFrame(np.column_stack([2.0 * np.cos(ang), np.sin(ang)]), closed=closed)
        s = np.linspace(-0.5, frame.length + 0.5, 301)
        d = np.linspace(-0.2, 0.2, 301)
        np.testing.assert_allclose(frame.poses(s, d), [frame.pose_at(a, b) for a, b in zip(s, d)], atol=1e-12)
    square = FrenetFrame([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(square.poses([0.25, 0.5, 1.0, 1.5, 1.75])[:, 2],
                               [0.0, 0.0, math.pi / 4, math.pi / 2, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(square.poses(2.5, extend=True), [1.0, 1.5, math.pi / 2])  # straight off the end


@pytest.mark.parametrize("pts, match", [([[0.0, 0.0], [0.0, 0.0]], "distinct"), ([[0.0, 0.0]], "shape"),
                                        ([[0.0, 0.0], [np.nan, 1.0]], "non-finite"),
                                        ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], "shape")])
def test_frame_rejects_bad_polylines(pts: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FrenetFrame(np.asarray(pts))


# ---------------------------------------------------------------- closed-loop tracking

def test_tracks_lane_change_from_planned_trajectory() -> None:
    t, traj = mpc_bench.lane_change_trajectory(0.5, 3.0, 0.556)
    path = FrenetFrame(traj[:, :2])
    run = closed_loop(MPCTracker(P), lambda tt, x: reference_from_trajectory(t, traj, tt, DT, H),
                      traj[0], duration=(path.length - 2.0) / 0.556, path=path)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.01
    assert np.sqrt(np.mean(run["lat"] ** 2)) < 0.003
    assert run["x"][-1, 1] == pytest.approx(0.5, abs=0.005)  # arrived in the other lane
    assert_constraints(run)


def test_tracks_curve_across_heading_wrap() -> None:
    """Radius 2.5 m, 180 deg left from heading pi/2: the heading crosses +-pi mid-curve."""
    path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), math.pi / 2,
                                         [(1.0, 0.0), (math.pi * 2.5, 1 / 2.5), (2.0, 0.0)]))
    x0 = np.array([*path.pose_at(0.0), 0.556])
    run = closed_loop(MPCTracker(P), lane_keeping(path, 0.556), x0, duration=(path.length - 1.0) / 0.556,
                      path=path)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.01
    assert np.sqrt(np.mean(run["lat"] ** 2)) < 0.003
    assert wrap_angle(run["x"][-1, 2] - 1.5 * math.pi) == pytest.approx(0.0, abs=0.02)
    assert np.all(np.abs(run["x"][:, 3] - 0.556) < 0.01)  # speed held through the curve
    assert_constraints(run)


def test_tracks_junction_turn_with_faster_control_rate() -> None:
    """90 deg right turn, radius 1.2 m at 0.278 m/s, solving every 0.04 s (control period != dt)."""
    path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), 0.0, [(0.8, 0.0), (math.pi / 2 * 1.2, -1 / 1.2), (1.0, 0.0)]))
    tracker = MPCTracker(P, MPCConfig(control_period=0.04))
    run = closed_loop(tracker, lane_keeping(path, 0.278), np.array([*path.pose_at(0.0), 0.278]),
                      duration=(path.length - 0.4) / 0.278, path=path)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.01
    assert_constraints(run, period=0.04)


def test_slow_control_rate_plays_out_the_sequence() -> None:
    """Solving every 0.3 s (> dt) and applying ``input_at`` between solves still tracks the lane change."""
    t, traj = mpc_bench.lane_change_trajectory(0.5, 3.0, 0.556)
    path = FrenetFrame(traj[:, :2])
    tracker = MPCTracker(P, MPCConfig(control_period=0.3))
    x, steer, sol, t_sol = traj[0].copy(), 0.0, None, 0.0
    steers, lat = [0.0], []
    for i in range(int((path.length - 2.0) / 0.556 / SIM_DT)):
        now = i * SIM_DT
        if i % 15 == 0:
            sol, t_sol = tracker.solve(x, reference_from_trajectory(t, traj, now, DT, H), steer), now
            assert sol.ok
        accel, steer = sol.input_at(now - t_sol)
        if i % 5 == 0:  # inputs change at most every dt
            steers.append(steer)
        x = step(x, accel, steer, SIM_DT, P)
        lat.append(abs(path.project(x[0], x[1], extend=True)[1]))
    assert np.max(np.abs(np.diff(steers))) <= P.max_steer_rate * DT + TOL
    assert max(lat) < 0.01
    assert x[1] == pytest.approx(0.5, abs=0.005)


def test_heading_wrap_reference_given_on_the_other_branch() -> None:
    """Driving along -x: state heading near -pi, reference headings near +pi (and vice versa)."""
    line = FrenetFrame([[10.0, 0.0], [-10.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    ref[:, 2] = math.pi - 1e-3  # +pi branch
    tracker = MPCTracker(P)
    sol = tracker.solve([10.0, 0.0, -math.pi + 1e-3, 0.5], ref, 0.0)
    assert sol.ok
    assert abs(sol.steer) < 0.05  # no attempt to turn around by 2 pi
    assert np.all(np.abs(np.diff(sol.states[:, 2])) < 0.05)
    # alternating branches every call in closed loop stays on the line
    run = closed_loop(tracker, lambda t, x: reference_from_path(line, line.project(x[0], x[1])[0], 0.5, DT, H)
                      * np.array([1, 1, (-1) ** int(t / DT), 1]), np.array([10.0, 0.01, math.pi, 0.5]),
                      duration=4.0, path=line)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.011


# ---------------------------------------------------------------- constraints under demanding references

def test_constraints_hold_on_lateral_step() -> None:
    """Reference jumps a full lane (0.5 m) sideways: steer and steer rate saturate but hold."""
    line = FrenetFrame([[-10.0, 0.5], [50.0, 0.5]])
    run = closed_loop(MPCTracker(P), lane_keeping(line, 0.556), np.array([0.0, 0.0, 0.0, 0.556]), duration=4.0,
                      path=line, prev_steer=0.0)
    assert_constraints(run)
    assert np.max(np.abs(run["u"][:, 1])) == pytest.approx(P.max_steer, abs=1e-6)  # saturated at some point
    assert np.max(np.abs(run["u"][:, 1] - run["prev"])) == pytest.approx(P.max_steer_rate * DT, abs=1e-6)
    assert run["lat"][-1] < 0.005  # and it gets there


def test_speed_limits_hold() -> None:
    line = FrenetFrame([[-10.0, 0.0], [80.0, 0.0]])
    fast = closed_loop(MPCTracker(P), lane_keeping(line, 3.0), np.array([0.0, 0.0, 0.0, 0.3]), duration=4.0)
    assert_constraints(fast)
    assert fast["x"][:, 3].max() <= P.max_speed + 1e-6
    assert fast["x"][-1, 3] == pytest.approx(P.max_speed, abs=0.01)
    stop = closed_loop(MPCTracker(P), lane_keeping(line, 0.0), np.array([0.0, 0.0, 0.0, 0.556]), duration=3.0)
    assert_constraints(stop)
    assert stop["x"][-1, 3] < 0.01
    # handed over above max_speed: still feasible, brakes at the comfortable limit
    over = closed_loop(MPCTracker(P), lane_keeping(line, 0.5), np.array([0.0, 0.0, 0.0, 1.6]), duration=3.0)
    assert np.all(over["status"] == "solved")
    assert over["u"][0, 0] == pytest.approx(-P.max_decel, abs=1e-6)
    assert over["x"][-1, 3] == pytest.approx(0.5, abs=0.01)


def test_prev_steer_outside_limits_is_clamped() -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    sol = MPCTracker(P).solve([0.0, 0.0, 0.0, 0.5], reference_from_path(line, 0.0, 0.5, DT, H), prev_steer=3.0)
    assert sol.ok
    assert P.max_steer - P.max_steer_rate * DT - TOL <= sol.steer <= P.max_steer + TOL


# ---------------------------------------------------------------- fallbacks

def test_non_finite_input_falls_back_without_raising() -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    tracker = MPCTracker(P)
    sol = tracker.solve([np.nan, 0.0, 0.0, 0.5], ref, 0.1)
    assert not sol.ok and sol.status.startswith("fallback_brake")
    assert sol.accel == -P.max_decel and sol.steer == pytest.approx(0.1)
    good = tracker.solve([0.0, 0.0, 0.0, 0.5], ref, 0.0)
    assert good.ok
    bad_ref = ref.copy()
    bad_ref[4, 1] = np.inf
    sols = [tracker.solve([0.05, 0.0, 0.0, 0.5], bad_ref, good.steer)]
    # the previous plan is replayed (shifted) for half the horizon, then the car brakes
    assert sols[0].status.startswith("fallback_shifted")
    np.testing.assert_allclose(sols[0].inputs[:-1], good.inputs[1:], atol=1e-9)
    for _ in range(H):
        sols.append(tracker.solve([0.05, 0.0, 0.0, 0.5], bad_ref, sols[-1].steer))
    kinds = [s.status.split(":")[0] for s in sols]
    assert kinds[:H // 2] == ["fallback_shifted"] * (H // 2)
    assert set(kinds[H // 2:]) == {"fallback_brake"}
    assert all(abs(b.steer - a.steer) <= P.max_steer_rate * DT + TOL for a, b in zip(sols, sols[1:]))
    assert tracker.solve([0.05, 0.0, 0.0, 0.5], ref, sols[-1].steer).ok  # recovers with good input
    assert not np.any(np.isfinite(tracker.solve([np.inf, 0, 0, 0], ref, 0.0).states))  # no fake prediction


def test_solver_failure_falls_back() -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    sol = MPCTracker(P, MPCConfig(max_iter=1)).solve([0.0, 0.1, 0.0, 0.5], ref, 0.0)
    assert sol.status.startswith("fallback_brake") and "maximum iterations" in sol.status
    assert sol.accel == -P.max_decel
    assert sol.states.shape == (H + 1, 4) and np.all(np.diff(sol.states[:, 3]) <= 0.0)


def test_reset_forgets_previous_plan() -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    tracker = MPCTracker(P)
    tracker.solve([0.0, 0.0, 0.0, 0.5], ref, 0.0)
    tracker.reset()
    assert tracker.solve([np.nan, 0.0, 0.0, 0.5], ref, 0.0).status.startswith("fallback_brake")
    # a teleported car (far from the previous plan) is re-linearised about the reference and tracked
    assert tracker.solve([0.0, 0.0, 0.0, 0.5], ref, 0.0).ok
    far = reference_from_path(line, 20.0, 0.5, DT, H)
    sol = tracker.solve([20.0, 0.05, 0.0, 0.5], far, 0.0)
    assert sol.ok and sol.steer < 0.0


# ---------------------------------------------------------------- benchmark smoke test

def test_bench_mpc_reports_all_fields() -> None:
    out = bench_mpc(seed=1)
    for key in ("median_ms", "p95_ms", "max_ms", "lateral_rms_m", "lateral_max_m", "n_solves", "scenarios"):
        assert key in out
    assert set(out["scenarios"]) == {"lane_change", "curve", "junction"}
    assert out["n_fallbacks"] == 0 and out["n_solves"] > 300
    assert out["lateral_max_m"] < 0.02  # includes the seeded initial offset of up to 1 cm
