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
import osqp
import pytest
import scipy.sparse as sp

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
OSQP = MPCConfig(solver="osqp")  # the sparse QP's own tests (its assembly, its extension calls, its failures)
H, DT, SIM_DT = CFG.horizon, CFG.dt, 0.02
TOL = 1e-9  # constraint slack accepted on the applied inputs (they are clipped, so this is rounding only)

Reference = Callable[[float, np.ndarray], np.ndarray]


@pytest.fixture(params=["daqp", "osqp"])
def solver(request) -> str:
    """The tracking, constraint and fallback behaviour holds with either QP solver (daqp: the default)."""
    return request.param


def tracker_of(solver: str, **config: float) -> MPCTracker:
    return MPCTracker(P, MPCConfig(solver=solver, **config))  # type: ignore[arg-type]


def closed_loop(tracker: MPCTracker, reference: Reference, x0: np.ndarray, duration: float,
                path: FrenetFrame | None = None, prev_steer: float = 0.0) -> dict[str, np.ndarray]:
    """Exact simulation at 0.02 s, MPC every control period, heading wrapped as SUMO would hand it over; the
    car is the tracker's (`tracker.params`)."""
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
        x = step(x, accel, steer, SIM_DT, tracker.params)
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
    tracker = MPCTracker(P, OSQP)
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

def test_tracks_lane_change_from_planned_trajectory(solver: str) -> None:
    t, traj = mpc_bench.lane_change_trajectory(0.5, 3.0, 0.556)
    path = FrenetFrame(traj[:, :2])
    run = closed_loop(tracker_of(solver), lambda tt, x: reference_from_trajectory(t, traj, tt, DT, H),
                      traj[0], duration=(path.length - 2.0) / 0.556, path=path)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.01
    assert np.sqrt(np.mean(run["lat"] ** 2)) < 0.003
    assert run["x"][-1, 1] == pytest.approx(0.5, abs=0.005)  # arrived in the other lane
    assert_constraints(run)


def test_tracks_curve_across_heading_wrap(solver: str) -> None:
    """Radius 2.5 m, 180 deg left from heading pi/2: the heading crosses +-pi mid-curve."""
    path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), math.pi / 2,
                                         [(1.0, 0.0), (math.pi * 2.5, 1 / 2.5), (2.0, 0.0)]))
    x0 = np.array([*path.pose_at(0.0), 0.556])
    run = closed_loop(tracker_of(solver), lane_keeping(path, 0.556), x0, duration=(path.length - 1.0) / 0.556,
                      path=path)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.01
    assert np.sqrt(np.mean(run["lat"] ** 2)) < 0.003
    assert wrap_angle(run["x"][-1, 2] - 1.5 * math.pi) == pytest.approx(0.0, abs=0.02)
    assert np.all(np.abs(run["x"][:, 3] - 0.556) < 0.01)  # speed held through the curve
    assert_constraints(run)


def test_tracks_junction_turn_with_faster_control_rate(solver: str) -> None:
    """90 deg right turn, radius 1.2 m at 0.278 m/s, solving every 0.04 s (control period != dt)."""
    path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), 0.0, [(0.8, 0.0), (math.pi / 2 * 1.2, -1 / 1.2), (1.0, 0.0)]))
    tracker = tracker_of(solver, control_period=0.04)
    run = closed_loop(tracker, lane_keeping(path, 0.278), np.array([*path.pose_at(0.0), 0.278]),
                      duration=(path.length - 0.4) / 0.278, path=path)
    assert np.all(run["status"] == "solved")
    assert run["lat"].max() < 0.01
    assert_constraints(run, period=0.04)


def test_slow_control_rate_plays_out_the_sequence(solver: str) -> None:
    """Solving every 0.3 s (> dt) and applying ``input_at`` between solves still tracks the lane change."""
    t, traj = mpc_bench.lane_change_trajectory(0.5, 3.0, 0.556)
    path = FrenetFrame(traj[:, :2])
    tracker = tracker_of(solver, control_period=0.3)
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


def test_heading_wrap_reference_given_on_the_other_branch(solver: str) -> None:
    """Driving along -x: state heading near -pi, reference headings near +pi (and vice versa)."""
    line = FrenetFrame([[10.0, 0.0], [-10.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    ref[:, 2] = math.pi - 1e-3  # +pi branch
    tracker = tracker_of(solver)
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

def test_constraints_hold_on_lateral_step(solver: str) -> None:
    """Reference jumps a full lane (0.5 m) sideways: steer and steer rate saturate but hold."""
    line = FrenetFrame([[-10.0, 0.5], [50.0, 0.5]])
    run = closed_loop(tracker_of(solver), lane_keeping(line, 0.556), np.array([0.0, 0.0, 0.0, 0.556]), duration=4.0,
                      path=line, prev_steer=0.0)
    assert_constraints(run)
    assert np.max(np.abs(run["u"][:, 1])) == pytest.approx(P.max_steer, abs=1e-6)  # saturated at some point
    assert np.max(np.abs(run["u"][:, 1] - run["prev"])) == pytest.approx(P.max_steer_rate * DT, abs=1e-6)
    assert run["lat"][-1] < 0.005  # and it gets there


def test_speed_limits_hold(solver: str) -> None:
    line = FrenetFrame([[-10.0, 0.0], [80.0, 0.0]])
    fast = closed_loop(tracker_of(solver), lane_keeping(line, 3.0), np.array([0.0, 0.0, 0.0, 0.3]), duration=4.0)
    assert_constraints(fast)
    assert fast["x"][:, 3].max() <= P.max_speed + 1e-6
    assert fast["x"][-1, 3] == pytest.approx(P.max_speed, abs=0.01)
    stop = closed_loop(tracker_of(solver), lane_keeping(line, 0.0), np.array([0.0, 0.0, 0.0, 0.556]), duration=3.0)
    assert_constraints(stop)
    assert stop["x"][-1, 3] < 0.01
    # handed over above max_speed: still feasible, brakes at the comfortable limit
    over = closed_loop(tracker_of(solver), lane_keeping(line, 0.5), np.array([0.0, 0.0, 0.0, 1.6]), duration=3.0)
    assert np.all(over["status"] == "solved")
    assert over["u"][0, 0] == pytest.approx(-P.max_decel, abs=1e-6)
    assert over["x"][-1, 3] == pytest.approx(0.5, abs=0.01)


def test_prev_steer_outside_limits_is_clamped(solver: str) -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    sol = tracker_of(solver).solve([0.0, 0.0, 0.0, 0.5], reference_from_path(line, 0.0, 0.5, DT, H), prev_steer=3.0)
    assert sol.ok
    assert P.max_steer - P.max_steer_rate * DT - TOL <= sol.steer <= P.max_steer + TOL


# ---------------------------------------------------------------- fallbacks

def test_non_finite_input_falls_back_without_raising(solver: str) -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    tracker = tracker_of(solver)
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


def test_osqp_iteration_limit_falls_back() -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    sol = MPCTracker(P, MPCConfig(max_iter=1, solver="osqp")).solve([0.0, 0.1, 0.0, 0.5], ref, 0.0)
    assert sol.status.startswith("fallback_brake") and "maximum iterations" in sol.status
    assert sol.accel == -P.max_decel
    assert sol.states.shape == (H + 1, 4) and np.all(np.diff(sol.states[:, 3]) <= 0.0)


def test_reset_forgets_previous_plan(solver: str) -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    ref = reference_from_path(line, 0.0, 0.5, DT, H)
    tracker = tracker_of(solver)
    tracker.solve([0.0, 0.0, 0.0, 0.5], ref, 0.0)
    tracker.reset()
    assert tracker.solve([np.nan, 0.0, 0.0, 0.5], ref, 0.0).status.startswith("fallback_brake")
    # a teleported car (far from the previous plan) is re-linearised about the reference and tracked
    assert tracker.solve([0.0, 0.0, 0.0, 0.5], ref, 0.0).ok
    far = reference_from_path(line, 20.0, 0.5, DT, H)
    sol = tracker.solve([20.0, 0.05, 0.0, 0.5], far, 0.0)
    assert sol.ok and sol.steer < 0.0



# ---------------------------------------------------------------- where on the map, at what scale

FULL = VehicleParams(length=4.5, width=1.8, wheelbase=2.7, rear_overhang=0.9, max_steer=0.6, max_steer_rate=0.6,
                     max_accel=2.6, max_decel=4.5, emergency_decel=9.0, max_speed=42.5)


def full_scale_config(solver: str = "osqp") -> MPCConfig:
    """The MPC settings of a 4.5 m car at 28 m/s in 3.5 m lanes (`DriverConfig.for_vehicle`'s scaling)."""
    from tprl_sumo.scaling import Scale, scaled

    return scaled(MPCConfig(solver=solver), Scale.of(4.5, 3.5, 28.0))


@pytest.mark.parametrize("offset", [(0.0, 0.0), (350.0, -100.0), (20000.0, 15000.0)])
def test_solution_does_not_depend_on_where_the_map_puts_the_car(offset: tuple[float, float], solver: str) -> None:
    """The same manoeuvre anywhere on the map gets the same inputs (the QP is posed relative to the car:
    in world coordinates OSQP's relative tolerance grew with the distance from the map's origin)."""
    def run(dx: float, dy: float) -> np.ndarray:
        path = FrenetFrame(mpc_bench.arc_path((dx, dy), 0.3, [(60.0, 0.0), (200.0, 1 / 150.0)], ds=0.5))
        tracker = MPCTracker(FULL, full_scale_config(solver))
        speeds = np.linspace(28.0, 23.0, H + 1)
        return closed_loop(tracker, lambda t, x: reference_from_path(
            path, path.project(x[0], x[1], extend=True)[0], speeds, DT, H), np.array([dx, dy, 0.3, 28.0]), 2.0)["u"]

    # equal to OSQP's tolerance (in world coordinates the inputs differed by up to 2.4 m/s^2)
    np.testing.assert_allclose(run(*offset), run(0.0, 0.0), rtol=0, atol=2e-3)


def test_full_scale_car_follows_a_planned_slow_down_in_a_curve(solver: str) -> None:
    """A 4.5 m car at 28 m/s tracks a lane change that slows to 23 m/s in a 150 m curve 360 m from the map's
    origin (soak highway_ring episode 56: the warm-started solve stopped at the tolerance with the car still at
    28 m/s, 18 m ahead of the plan, and it left the road)."""
    cfg = full_scale_config(solver)
    lane = FrenetFrame(mpc_bench.arc_path((330.0, -75.0), 1.0, [(20.0, 0.0), (300.0, 1 / 150.0)], ds=0.5))
    t = np.arange(0.0, 6.01, 0.02)
    v = np.maximum(28.0 - 4.2 * t, 23.0)  # the episode's plan: 28 -> 23 m/s in 1.2 s
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.02)])
    u = np.clip(t / 5.0, 0.0, 1.0)
    d = 3.5 * (1.0 - u**3 * (10.0 - 15.0 * u + 6.0 * u * u))  # a quintic from the left lane to this one
    traj = np.column_stack([lane.xy(s, d), lane.heading(s), v])
    traj[:, 2] = np.unwrap(traj[:, 2] + np.arctan2(np.gradient(d), np.gradient(s)))
    tracker = MPCTracker(FULL, cfg)
    run = closed_loop(tracker, lambda tt, x: reference_from_trajectory(t, traj, tt, DT, H), traj[0], 6.0)
    ends = traj[1:len(run["x"]) + 1]
    ex, ey = run["x"][:, 0] - ends[:, 0], run["x"][:, 1] - ends[:, 1]
    c, sn = np.cos(ends[:, 2]), np.sin(ends[:, 2])
    lon, lat = np.abs(ex * c + ey * sn), np.abs(ey * c - ex * sn)
    # (the controller: lateral <= 6 mm, along the plan <= 0.16 m while braking near the car's limit)
    assert lat.max() < 0.05 and lon.max() < 0.35, f"errors up to {lat.max():.3f} m across, {lon.max():.3f} m along"
    assert abs(run["x"][-1, 3] - 23.0) < 0.1


# ---------------------------------------------------------------- the QP handed to OSQP (fast assembly)

def _reference_linearise(xs: np.ndarray, us: np.ndarray, dt: float, wb: float) -> tuple[np.ndarray, np.ndarray]:
    """The bicycle's Jacobian ``(H, 11)`` (``_jac_pattern`` order) and next states: the plain per-entry formulas."""
    psi, v = xs[:, 2], xs[:, 3]
    a, d = us[:, 0], us[:, 1]
    s = v * dt + 0.5 * a * dt * dt
    tan_d = np.tan(d)
    kap = tan_d / wb
    th = 0.5 * kap * s
    th2 = th * th
    if float(np.max(np.abs(th))) < 0.2:
        g = 1.0 - th2 * (1.0 / 6.0 - th2 / 120.0)
        dg = th * (th2 / 30.0 - 1.0 / 3.0)
    else:
        small = np.abs(th) < 1e-4
        th_safe = np.where(small, 1.0, th)
        g = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th_safe)
        dg = np.where(small, -th / 3.0, (np.cos(th) - g) / th_safe)
    mid = psi + th
    c, sn = np.cos(mid), np.sin(mid)
    sg = s * g
    dth_x = s * (dg * c - g * sn)
    dth_y = s * (dg * sn + g * c)
    ds_x = g * c + dth_x * 0.5 * kap
    ds_y = g * sn + dth_y * 0.5 * kap
    dk_th = 0.5 * s * (1.0 + tan_d * tan_d) / wb
    jac = np.column_stack([-sg * sn, ds_x * dt, ds_x * (0.5 * dt * dt), dth_x * dk_th,
                           sg * c, ds_y * dt, ds_y * (0.5 * dt * dt), dth_y * dk_th,
                           kap * dt, kap * (0.5 * dt * dt), 2.0 * dk_th])
    nxt = np.column_stack([xs[:, 0] + sg * c, xs[:, 1] + sg * sn, psi + 2.0 * th, v + a * dt])
    return jac, nxt


def reference_qp(tracker: MPCTracker, plan: tuple[np.ndarray, np.ndarray] | None, state: np.ndarray,
                 reference: np.ndarray, prev_steer: float) -> dict[str, np.ndarray | None]:
    """The QP of one solve built from scratch: dense P (upper triangle) and A placed block by block per stage
    (no index maps, no fixed pattern), q, l, u and the warm start, with the formulas of the module docstring
    written out as plain numpy (each number by the same operations as before the fast assembly), positions
    relative to the state's. ``plan`` = the tracker's previous ``(states, inputs)`` before the call."""
    cfg, prm, h, dt = tracker.config, tracker.params, tracker.config.horizon, tracker.config.dt
    two_pi = 2.0 * math.pi
    x0 = np.array(state, dtype=float)
    x0[3] = max(x0[3], 0.0)
    prev = min(max(float(prev_steer), -prm.max_steer), prm.max_steer)
    ref = np.array(reference, dtype=float)
    origin = x0[:2].copy()  # positions relative to the state's
    x0[:2] = 0.0
    ref[:, :2] -= origin
    psi = ref[:, 2].copy()  # unwrapped onto the state's branch
    dpsi = np.diff(psi)
    ref[:, 2] = np.cumsum(np.concatenate([[psi[0] + two_pi * round((x0[2] - psi[0]) / two_pi)],
                                          dpsi - two_pi * np.round(dpsi / two_pi)]))
    # feed-forward inputs of the reference
    ds = np.hypot(np.diff(ref[:, 0]), np.diff(ref[:, 1]))
    kap = np.where(ds > 1e-6, np.diff(ref[:, 2]) / np.maximum(ds, 1e-6), 0.0)
    u_ref = np.column_stack([np.clip(np.diff(ref[:, 3]) / dt, -prm.max_decel, prm.max_accel),
                             np.clip(np.arctan(prm.wheelbase * kap), -prm.max_steer, prm.max_steer)])
    # nominal: the previous plan shifted by one control period, unless it is too far from the state
    xs = us = None
    if cfg.warm_start and plan is not None:
        states, inputs = plan
        ext_s = np.concatenate([states, 2.0 * states[-1:] - states[-2:-1]])
        ext_u = np.concatenate([inputs, inputs[-1:]])
        if cfg.period / dt == 1.0:
            xs, us = ext_s[1:].copy(), ext_u[1:]
        else:  # linear interpolation at t_k + period
            t = np.arange(h + 1) + cfg.period / dt
            i0 = np.minimum(np.floor(t).astype(np.int64), h)
            frac = (t - i0)[:, None]
            xs = (1.0 - frac) * ext_s[i0] + frac * ext_s[np.minimum(i0 + 1, h + 1)]
            us = ext_u[i0[:h]]
        turns = round((x0[2] - xs[0, 2]) / two_pi)
        if turns:
            xs[:, 2] += two_pi * turns
        xs[:, :2] -= origin
        gap = xs[0] - x0
        if math.hypot(gap[0], gap[1]) > cfg.max_nominal_dev[0] or abs(gap[2]) > cfg.max_nominal_dev[1]:
            xs = us = None
    if xs is None or us is None:
        xs, us = ref, u_ref
        warm = np.concatenate([ref.ravel(), u_ref.ravel()]) if cfg.warm_start else None
    else:
        warm = np.concatenate([xs.ravel(), us.ravel()])
    jac, nxt = _reference_linearise(xs[:h], us, dt, prm.wheelbase)
    xu = np.concatenate([xs[:h], us], axis=1)
    off = nxt - xu[:, :4]  # f(xbar, ubar) - A_k xbar - B_k ubar, the identity and v+ = v + a dt folded in
    off[:, :3] -= np.add.reduceat(jac * xu[:, [2, 3, 4, 5, 2, 3, 4, 5, 3, 4, 5]], [0, 4, 8], axis=1)
    off[:, 3] -= dt * us[:, 0]

    n, iu0 = 4 * (h + 1) + 2 * h, 4 * (h + 1)
    def ix(k: int, i: int) -> int:
        return 4 * k + i
    def iu(k: int, j: int) -> int:
        return iu0 + 2 * k + j
    P, q = np.zeros((n, n)), np.zeros(n)
    w_rate = cfg.w_steer_rate / dt**2
    for k in range(1, h + 1):
        wk = cfg.terminal_factor if k == h else 1.0
        w = 2.0 * wk
        c, s = np.cos(ref[k, 2]), np.sin(ref[k, 2])
        bxx = w * (cfg.w_lon * c * c + cfg.w_lat * s * s)  # 2 R^T diag(w_lon, w_lat) R
        bxy = w * ((cfg.w_lon - cfg.w_lat) * c * s)
        byy = w * (cfg.w_lon * s * s + cfg.w_lat * c * c)
        P[ix(k, 0), ix(k, 0)], P[ix(k, 0), ix(k, 1)], P[ix(k, 1), ix(k, 1)] = bxx, bxy, byy
        P[ix(k, 2), ix(k, 2)] = 2.0 * cfg.w_heading * wk
        P[ix(k, 3), ix(k, 3)] = 2.0 * cfg.w_speed * wk
        q[ix(k, 0)] = -(bxx * ref[k, 0] + bxy * ref[k, 1])
        q[ix(k, 1)] = -(bxy * ref[k, 0] + byy * ref[k, 1])
        q[ix(k, 2)] = -2.0 * (cfg.w_heading * wk) * ref[k, 2]
        q[ix(k, 3)] = -2.0 * (cfg.w_speed * wk) * ref[k, 3]
    for k in range(h):
        P[iu(k, 0), iu(k, 0)] = 2.0 * cfg.w_accel
        P[iu(k, 1), iu(k, 1)] = 2.0 * (cfg.w_steer + (2.0 * w_rate if k < h - 1 else w_rate))
        if k:
            P[iu(k - 1, 1), iu(k, 1)] = -2.0 * w_rate
        q[iu(k, 0)] = -2.0 * cfg.w_accel * u_ref[k, 0]
        q[iu(k, 1)] = -2.0 * cfg.w_steer * u_ref[k, 1]
    q[iu(0, 1)] -= 2.0 * w_rate * prev

    m = 4 + 4 * h + 2 * h + h + h
    A, lo, hi = np.zeros((m, n)), np.zeros(m), np.zeros(m)
    for i in range(4):  # x_0 = state
        A[i, ix(0, i)] = 1.0
        lo[i] = hi[i] = x0[i]
    for k in range(h):  # x_{k+1} - A_k x_k - B_k u_k = off_k
        jk = jac[k]
        a_k = np.eye(4)
        a_k[0, 2:], a_k[1, 2:], a_k[2, 3] = jk[[0, 1]], jk[[4, 5]], jk[8]
        b_k = np.array([jk[[2, 3]], jk[[6, 7]], jk[[9, 10]], [dt, 0.0]])
        rows = slice(4 + 4 * k, 8 + 4 * k)
        A[rows, ix(k + 1, 0):ix(k + 1, 4)] = np.eye(4)
        A[rows, ix(k, 0):ix(k, 4)] = -a_k
        A[rows, iu(k, 0):iu(k, 2)] = -b_k
        lo[rows] = hi[rows] = off[k]
    r_box, r_rate, r_v = 4 + 4 * h, 4 + 6 * h, 4 + 7 * h
    for k in range(h):
        A[r_box + 2 * k, iu(k, 0)] = A[r_box + 2 * k + 1, iu(k, 1)] = 1.0
        lo[r_box + 2 * k], hi[r_box + 2 * k] = -prm.max_decel, prm.max_accel
        lo[r_box + 2 * k + 1], hi[r_box + 2 * k + 1] = -prm.max_steer, prm.max_steer
        A[r_rate + k, iu(k, 1)] = 1.0
        if k:
            A[r_rate + k, iu(k - 1, 1)] = -1.0
            lo[r_rate + k], hi[r_rate + k] = -prm.max_steer_rate * dt, prm.max_steer_rate * dt
        A[r_v + k, ix(k + 1, 3)] = 1.0
        hi[r_v + k] = max(prm.max_speed, x0[3] - prm.max_decel * dt * (k + 1))
    dd0 = prm.max_steer_rate * min(cfg.period, dt)
    lo[r_rate], hi[r_rate] = prev - dd0, prev + dd0
    inf = osqp.constant("OSQP_INFTY")
    return {"P": P, "q": q, "A": A, "l": np.maximum(lo, -inf), "u": np.minimum(hi, inf), "warm": warm}


class _HandOver:
    """Stands in for OSQP's extension object under a tracker: records the data of every solve, then forwards."""

    def __init__(self, ext: object) -> None:
        self.ext, self.calls, self._cur = ext, [], {}

    def update_data_vec(self, q: np.ndarray, l: np.ndarray, u: np.ndarray) -> None:  # noqa: E741
        self._cur = {"q": q.copy(), "l": l.copy(), "u": u.copy(), "warm": None}
        self.ext.update_data_vec(q=q, l=l, u=u)

    def update_data_mat(self, P_x: np.ndarray, P_i: None, A_x: np.ndarray, A_i: None) -> None:
        assert P_i is None and A_i is None  # every entry, in the fixed pattern's order
        self._cur.update(Px=P_x.copy(), Ax=A_x.copy())
        self.ext.update_data_mat(P_x=P_x, P_i=None, A_x=A_x, A_i=None)

    def warm_start(self, x: np.ndarray, y: None) -> None:
        self._cur["warm"] = x.copy()
        self.ext.warm_start(x, y)

    def solve(self) -> None:
        self.calls.append(self._cur)
        self.ext.solve()

    def __getattr__(self, name: str) -> object:  # info, solution
        return getattr(self.ext, name)


def assert_hands_over_the_reference_qp(tracker: MPCTracker, calls: list) -> None:
    """Drive ``tracker`` through ``calls`` = [(state, reference, prev_steer)] and compare each QP handed to
    OSQP with :func:`reference_qp` of the same inputs: every matrix entry and vector element exactly equal."""
    assert tracker._ext is not None
    hand = _HandOver(tracker._ext)
    tracker._ext = hand
    (p_ind, p_ptr), (a_ind, a_ptr) = tracker._pattern["P"], tracker._pattern["A"]
    n = tracker._n
    m = len(tracker._l)
    for state, reference, prev_steer in calls:
        plan = tracker._prev
        expect = reference_qp(tracker, plan, state, reference, prev_steer)
        tracker.solve(state, reference, prev_steer)
        got = hand.calls[-1]
        assert len(got["Px"]) == len(p_ind) and len(got["Ax"]) == len(a_ind)  # the fixed pattern
        np.testing.assert_array_equal(sp.csc_matrix((got["Px"], p_ind, p_ptr), shape=(n, n)).toarray(), expect["P"])
        np.testing.assert_array_equal(sp.csc_matrix((got["Ax"], a_ind, a_ptr), shape=(m, n)).toarray(), expect["A"])
        for key in ("q", "l", "u"):
            np.testing.assert_array_equal(got[key], expect[key], err_msg=key)
        if expect["warm"] is None:
            assert got["warm"] is None
        else:
            np.testing.assert_array_equal(got["warm"], expect["warm"])
    assert len(hand.calls) == len(calls)


def _bench_case(name: str) -> tuple[MPCConfig, FrenetFrame, Callable[[float, np.ndarray], np.ndarray], np.ndarray]:
    """The bench's scenarios (`tprl_sumo.bench.mpc`): config (OSQP's), path, reference(t, state), start state."""
    if name == "lane_change":
        t, traj = mpc_bench.lane_change_trajectory(0.5, 3.0, 0.556)
        return OSQP, FrenetFrame(traj[:, :2]), lambda tt, x: reference_from_trajectory(t, traj, tt, DT, H), traj[0]
    if name == "curve":
        path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), math.pi / 2,
                                             [(1.0, 0.0), (math.pi * 2.5, 1 / 2.5), (2.0, 0.0)]))
        speed, cfg = 0.556, OSQP
    else:  # the junction turn, also at the faster control rate (previous plan shifted by a fraction of dt)
        path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), 0.0, [(1.0, 0.0), (math.pi / 2 * 1.2, -1 / 1.2),
                                                                 (1.5, 0.0)]))
        speed, cfg = 0.278, (MPCConfig(control_period=0.04, solver="osqp") if name == "junction_fast" else OSQP)
    return cfg, path, lane_keeping(path, speed), np.array([*path.pose_at(0.0), speed])


@pytest.mark.parametrize("name", ["lane_change", "curve", "junction", "junction_fast"])
def test_fast_assembly_equals_reference_build_in_closed_loop(name: str) -> None:
    """The bench's drives: every QP handed to OSQP is exactly the reference build of the same inputs."""
    cfg, path, reference, x = _bench_case(name)
    tracker = MPCTracker(P, cfg)
    every = int(round(cfg.period / SIM_DT))
    calls, steer, accel = [], 0.0, 0.0
    probe = MPCTracker(P, cfg)  # drives the loop; the tracker under test replays the same calls
    for i in range(int(round((path.length - 1.0) / x[3] / SIM_DT))):
        if i % every == 0:
            meas = x.copy()
            meas[2] = wrap_angle(meas[2])
            ref = reference(i * SIM_DT, meas)
            calls.append((meas, ref, steer))
            sol = probe.solve(meas, ref, steer)
            accel, steer = sol.accel, sol.steer
        x = step(x, accel, steer, SIM_DT, P)
    assert len(calls) > 50
    assert_hands_over_the_reference_qp(tracker, calls)
    # and the tracker under test drove exactly as the probe did (same QPs, same solutions)
    np.testing.assert_array_equal(tracker._prev[0], probe._prev[0])


@pytest.mark.parametrize("name", ["lane_change", "curve", "junction", "junction_fast"])
def test_fast_assembly_equals_reference_build_on_random_states(name: str) -> None:
    """Random states about the bench's references: offsets that keep or drop the shifted plan, speeds above
    max_speed, steer angles outside the limits, resets; and fast, tight curves (the large-angle branch of the
    linearisation, |th| >= 0.2)."""
    cfg, path, reference, x_start = _bench_case(name)
    rng = np.random.default_rng(sum(map(ord, name)))
    tracker = MPCTracker(P, cfg)
    calls = []
    for i in range(60):
        t = rng.uniform(0.0, 0.8 * path.length / x_start[3])
        x = np.array([*path.pose_at(min(x_start[3] * t, path.length)), x_start[3]])
        x[:2] += rng.normal(scale=rng.choice([0.01, 0.2]), size=2)
        x[2] = wrap_angle(x[2] + rng.normal(scale=rng.choice([0.05, 0.6])))
        x[3] = rng.choice([0.0, rng.uniform(0.0, 0.8), rng.uniform(1.0, 2.0)])
        ref = reference(t, x)
        if i % 7 == 3:  # a random walk of a reference, fast
            ref = np.cumsum(rng.normal(scale=0.2, size=(H + 1, 4)), axis=0) + x
            ref[:, 3] = np.abs(ref[:, 3])
        calls.append((x, ref, float(rng.uniform(-0.8, 0.8))))
    # fast and tight: a 0.6 m radius at 3 m/s from a cold start (the nominal is the reference itself)
    arc = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), 0.0, [(0.3, 0.0), (math.pi * 0.6, 1 / 0.6), (2.0, 0.0)]))
    fast = reference_from_path(arc, 0.0, 3.0, DT, H)
    assert_hands_over_the_reference_qp(tracker, calls[:30])
    tracker.reset()
    assert_hands_over_the_reference_qp(tracker, [(fast[0], fast, 0.3)] + calls[30:])
    # that curve saturates the feed-forward steer, so th = tan(max_steer) / L * (3 m/s * dt) / 2 on it
    assert math.atan(P.wheelbase / 0.6) > P.max_steer and 0.5 * math.tan(P.max_steer) / P.wheelbase * 3.0 * DT > 0.2


def test_public_osqp_api_gives_the_same_solutions() -> None:
    """Without the direct extension calls (another OSQP build): the same QPs through `OSQP.update`/`solve`
    give bit-for-bit the same solutions."""
    cfg, path, reference, x = _bench_case("curve")
    fast, public = MPCTracker(P, cfg), MPCTracker(P, cfg)
    public._ext = None
    steer = 0.0
    for i in range(80):
        meas = x.copy()
        meas[2] = wrap_angle(meas[2])
        ref = reference(i * DT, meas)
        a, b = fast.solve(meas, ref, steer), public.solve(meas, ref, steer)
        assert a.status == b.status and a.iterations == b.iterations
        np.testing.assert_array_equal(a.inputs, b.inputs)
        np.testing.assert_array_equal(a.states, b.states)
        steer = a.steer
        for _ in range(5):
            x = step(x, a.accel, a.steer, SIM_DT, P)


# ---------------------------------------------------------------- benchmark smoke test

def test_bench_mpc_reports_all_fields() -> None:
    out = bench_mpc(seed=1)
    for key in ("median_ms", "p95_ms", "max_ms", "lateral_rms_m", "lateral_max_m", "n_solves", "scenarios"):
        assert key in out
    assert set(out["scenarios"]) == {"lane_change", "curve", "junction"}
    assert out["n_fallbacks"] == 0 and out["n_solves"] > 300
    assert out["lateral_max_m"] < 0.02  # includes the seeded initial offset of up to 1 cm
