"""Tests of the time-dependent hybrid A* lane-change planner (tprl_sumo.planning.hybrid_astar).

Trajectories are checked here with our own shapely / FrenetFrame code, independent of the planner's covering
circles and of its corridor projection. No timing assertions (shared, noisy machine): deterministic scenarios
get a generous budget; the property test only checks what a successful plan returns.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tprl_sumo.bench.planner import bench_planner
from tprl_sumo.planning import oracle
from tprl_sumo.planning.hybrid_astar import (
    Corridor,
    HybridAStar,
    ObstaclePrediction,
    PlannerConfig,
    PlanResult,
    Trajectory,
    predict_along_frame,
)
from tprl_sumo.planning.oracle import validate_trajectory
from tprl_sumo.planning.vehicle import VehicleParams, footprint_corners
from tprl_sumo.sim.frenet import FrenetFrame

W = 0.5  # lane width [m]
PARAMS = VehicleParams()
KMAX = math.tan(PARAMS.max_steer) / PARAMS.wheelbase
GENEROUS = PlannerConfig(work_budget=1_000_000)


# ------------------------------------------------------------------------------------------------ geometry
@cache
def frame_of(kind: str) -> FrenetFrame:
    """Reference lines (lane 0 centre): straight 40 m; oval (10 m straights, road-centre radius 2.5 m, CCW,
    lane 0 outside); 90 deg left / right turn of road-centre radius 1.2 m between straights."""
    ds = 0.05
    if kind == "straight":
        n = 801
        return FrenetFrame(np.stack([np.linspace(0, 40, n), np.zeros(n)], 1), closed=False)
    if kind == "oval":
        r, half = 2.75, 5.0
        parts = []
        for x0, x1, y in ((-half, half, -r), (half, -half, r)):
            n = int(abs(x1 - x0) / ds)
            parts.append(np.stack([np.linspace(x0, x1, n, endpoint=False), np.full(n, y)], 1))
        n_a = int(math.pi * r / ds)
        a = np.linspace(-math.pi / 2, math.pi / 2, n_a, endpoint=False)
        right = np.stack([half + r * np.cos(a), r * np.sin(a)], 1)
        left = np.stack([-half - r * np.cos(a), -r * np.sin(a)], 1)
        return FrenetFrame(np.vstack([parts[0], right, parts[1], left]), closed=True)
    if kind in ("turn_left", "turn_right"):
        sign = 1.0 if kind == "turn_left" else -1.0
        r = 1.2 + 0.25 * sign  # lane 0 is on the outside of a left turn
        n_in = 100
        p_in = np.stack([np.linspace(-5, 0, n_in, endpoint=False), np.zeros(n_in)], 1)
        a = np.linspace(0, math.pi / 2, 40, endpoint=False)
        arc = np.stack([r * np.sin(a), sign * r * (1 - np.cos(a))], 1)
        yy = sign * (r + np.linspace(0, 7, 141))
        return FrenetFrame(np.vstack([p_in, arc, np.stack([np.full(141, r), yy], 1)]), closed=False)
    raise ValueError(kind)


@cache
def planner_of(kind: str, work_budget: int = 1_000_000) -> HybridAStar:
    return HybridAStar(Corridor(frame_of(kind), W, 2), PARAMS, PlannerConfig(work_budget=work_budget))


def ego_state(frame: FrenetFrame, s_centre: float, d: float, v: float) -> np.ndarray:
    """Rear-axle state whose body centre is at (s, d), heading along the lane."""
    c = np.asarray(frame.xy(s_centre, d))
    psi = float(frame.heading(s_centre))
    back = PARAMS.rear_axle_to_centre_dist
    return np.array([c[0] - back * math.cos(psi), c[1] - back * math.sin(psi), psi, v])


def vehicle(frame: FrenetFrame, s: float, lane: int, v: float, vid: str) -> ObstaclePrediction:
    return predict_along_frame(frame, s, lane * W, v, 0.0, 16.0, 0.1, 0.5, 0.25, vid)


# ------------------------------------------------------------------------------------------------ independent checks
def obstacle_boxes(ob: ObstaclePrediction, t: np.ndarray) -> np.ndarray:
    """(T, 4, 2) corners of an obstacle at times t, interpolated from its prediction arrays (our own code)."""
    x = np.interp(t, ob.times, ob.xy[:, 0])
    y = np.interp(t, ob.times, ob.xy[:, 1])
    psi = np.interp(t, ob.times, np.unwrap(ob.psi))
    hl, hw = ob.length / 2, ob.width / 2
    lon = np.array([-hl, hl, hl, -hl])
    lat = np.array([-hw, -hw, hw, hw])
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    return np.stack([x[:, None] + c * lon - s * lat, y[:, None] + s * lon + c * lat], axis=-1)


def check_trajectory(traj: Trajectory, frame: FrenetFrame, obstacles: list[ObstaclePrediction],
                     target_lane: int, t0: float = 0.0) -> None:
    """Assert: time increasing from t0, kinematically feasible, inside the road, no overlap, ends on target."""
    t = traj.t
    assert abs(t[0] - t0) < 1e-9
    assert np.all(np.diff(t) > 0), "time must increase"
    assert np.all(traj.v >= -1e-9) and np.all(traj.v <= PARAMS.max_speed + 1e-9)
    step = np.hypot(np.diff(traj.x), np.diff(traj.y))
    dpsi = np.diff(traj.psi)
    # curvature bound (and hence heading continuity): |dpsi| <= kappa_max * ds between samples
    assert np.all(np.abs(dpsi) <= KMAX * step + 2e-3), f"curvature above limit: {np.max(np.abs(dpsi) - KMAX * step)}"
    moving = step > 5e-3
    if moving.any():
        course = np.arctan2(np.diff(traj.y), np.diff(traj.x))[moving]
        mid_psi = 0.5 * (traj.psi[1:] + traj.psi[:-1])[moving]
        assert np.max(np.abs(np.angle(np.exp(1j * (course - mid_psi))))) < 0.15, "heading not along the motion"
    # footprint inside the drivable lateral range, by projection on the frame itself
    corners = footprint_corners(traj.states(), PARAMS)  # (T, 4, 2)
    s_mid, _ = frame.project(traj.x[len(t) // 2], traj.y[len(t) // 2])
    _, d = frame.project(corners[..., 0].ravel(), corners[..., 1].ravel(), s_hint=float(s_mid), window=12.0)
    assert d.min() >= -W / 2 - 1e-3 and d.max() <= 1.5 * W + 1e-3, f"leaves the road: [{d.min()}, {d.max()}]"
    # no overlap with any predicted footprint at the same time
    ego = shapely.polygons(corners)
    for ob in obstacles:
        other = shapely.polygons(obstacle_boxes(ob, t))
        hit = shapely.intersects(ego, other)
        assert not hit.any(), f"overlaps {ob.vid} at t={t[np.argmax(hit)]:.2f}"
    # ends in the target lane centre, aligned with it
    s_end, d_end = frame.project(traj.x[-1], traj.y[-1], s_hint=float(s_mid), window=12.0)
    assert abs(d_end - target_lane * W) < 0.07
    assert abs(np.angle(np.exp(1j * (traj.psi[-1] - frame.heading(s_end))))) < 0.15


# ------------------------------------------------------------------------------------------------ success cases
@pytest.mark.parametrize("kind,s0,lane", [
    ("straight", 3.0, 0), ("straight", 3.0, 1),
    ("oval", 9.0, 0), ("oval", 11.5, 1),
    ("turn_left", 2.5, 0), ("turn_left", 3.5, 1), ("turn_right", 2.5, 0), ("turn_right", 3.5, 1),
])
def test_empty_road_lane_change(kind: str, s0: float, lane: int) -> None:
    fr = frame_of(kind)
    start = ego_state(fr, s0, lane * W, 0.556)
    res = planner_of(kind).plan(start, 0.0, 1 - lane, [], None, 0.556)
    assert res.ok and res.reason == "ok", res.detail
    check_trajectory(res.trajectory, fr, [], 1 - lane)
    np.testing.assert_allclose(res.trajectory.states()[0], start, atol=1e-9)


def test_empty_straight_nominal_geometry() -> None:
    """Full-lane change at 0.556 m/s: ~3 m and ~5-6 s (the paper's N = 300 steps of 0.02 s), first shot."""
    fr = frame_of("straight")
    res = planner_of("straight").plan(ego_state(fr, 3.0, 0.0, 0.556), 0.0, 1, [], None, 0.556)
    assert res.ok and res.expansions == 0 and res.shots == 1
    tr = res.trajectory
    length = float(np.sum(np.hypot(np.diff(tr.x), np.diff(tr.y))))
    assert 2.7 < length < 3.4
    assert 4.8 < tr.duration < 6.5
    dt = np.diff(tr.t)
    np.testing.assert_allclose(dt[:-1], GENEROUS.output_dt, atol=1e-9)


def test_slow_leader_speed_profile_keeps_gap() -> None:
    """A slow leader close ahead: the plan never closes in closer than the front gap rule while overlapping."""
    fr = frame_of("straight")
    start = ego_state(fr, 3.0, 0.0, 0.556)
    lead = vehicle(fr, 3.0 + 0.5 + 0.6, 0, 0.278, "leader")
    pl = planner_of("straight")
    res = pl.plan(start, 0.0, 1, [lead], 0.278, 0.556)
    assert res.ok, res.detail
    tr = res.trajectory
    check_trajectory(tr, fr, [lead], 1)
    cfg = pl.config
    corners = footprint_corners(tr.states(), PARAMS)
    centre = corners.mean(axis=1)
    s_e, _ = fr.project(centre[:, 0], centre[:, 1], s_hint=5.0, window=10.0)
    _, d_c = fr.project(corners[..., 0].ravel(), corners[..., 1].ravel(), s_hint=5.0, window=10.0)
    in_lane0 = d_c.reshape(-1, 4).min(axis=1) < W / 2  # some corner still in the leader's lane
    s_l = np.interp(tr.t, lead.times, lead.s)
    gap = s_l - s_e - 0.5
    closing = np.maximum(tr.v - 0.278, 0.0)
    req = cfg.front_min_gap + cfg.front_time_gap * tr.v + closing ** 2 / (2 * cfg.decel)
    assert np.all(gap[in_lane0] >= req[in_lane0] - 0.03)


# ------------------------------------------------------------------------------------------------ refusals
@pytest.mark.parametrize("lane,target", [(0, -1), (1, 2), (0, 5)])
def test_no_lane_on_that_side(lane: int, target: int) -> None:
    fr = frame_of("straight")
    res = planner_of("straight").plan(ego_state(fr, 3.0, lane * W, 0.5), 0.0, target, [], None, 0.556)
    assert not res.ok and res.reason == "no lane on that side" and res.trajectory is None


def test_blocked_target_lane_is_refused() -> None:
    """A platoon alongside at the ego's speed for the whole horizon (too long to wait out): refused."""
    fr = frame_of("straight")
    v = 0.5
    platoon = [vehicle(fr, s, 1, v, f"p{k}") for k, s in enumerate(np.arange(-4.0, 16.0, 0.6))]
    pl = HybridAStar(Corridor(fr, W, 2), PARAMS, PlannerConfig())
    res = pl.plan(ego_state(fr, 5.0, 0.0, v), 0.0, 1, platoon, None, 0.556)
    assert not res.ok and res.reason in ("no path", "timeout") and res.trajectory is None


def test_unsafe_and_off_road_starts() -> None:
    fr = frame_of("straight")
    pl = planner_of("straight")
    start = ego_state(fr, 5.0, 0.0, 0.5)
    overlapping = vehicle(fr, 5.2, 0, 0.5, "x")
    res = pl.plan(start, 0.0, 1, [overlapping], 0.5, 0.556)
    assert not res.ok and res.reason == "unsafe"
    res = pl.plan(ego_state(fr, 5.0, -0.3, 0.5), 0.0, 1, [], None, 0.556)
    assert not res.ok and res.reason == "off road"


# ------------------------------------------------------------------------------------------------ property test
@st.composite
def situations(draw):
    kind = draw(st.sampled_from(["straight", "oval", "turn_left", "turn_right"]))
    lane = draw(st.integers(0, 1))
    s_lo, s_hi = {"straight": (2.0, 15.0), "oval": (7.0, 13.0), "turn_left": (1.0, 4.5),
                  "turn_right": (1.0, 4.5)}[kind]
    s0 = draw(st.floats(s_lo, s_hi))
    v0 = draw(st.floats(0.2, 0.6))
    obs = []
    if draw(st.booleans()):
        gap = draw(st.floats(0.45, 3.0))
        v_l = draw(st.floats(0.15, 0.35))
        obs.append(("leader", s0 + 0.5 + gap, lane, v_l))
    n_t = draw(st.integers(0, 3))
    for j in range(n_t):
        obs.append((f"t{j}", s0 + draw(st.floats(-4.0, 6.0)), 1 - lane, draw(st.floats(0.15, 0.7))))
    return kind, lane, s0, v0, obs


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(situations())
def test_property_plans_are_safe_and_feasible(sit) -> None:
    kind, lane, s0, v0, spec = sit
    fr = frame_of(kind)
    obstacles = [vehicle(fr, s, ln, v, vid) for vid, s, ln, v in spec
                 if fr.closed or 0.0 <= s <= fr.length]
    leader = next((o for o in obstacles if o.vid == "leader"), None)
    res = planner_of(kind, 30_000).plan(ego_state(fr, s0, lane * W, v0), 0.0, 1 - lane, obstacles,
                                      None if leader is None else float(spec[0][3]), 0.556)
    assert isinstance(res, PlanResult)
    assert res.reason in ("ok", "unsafe", "no path", "timeout")
    if res.ok:
        check_trajectory(res.trajectory, fr, obstacles, 1 - lane)
    else:
        assert res.trajectory is None


# ------------------------------------------------------------------------------------------------ pieces
def test_corridor_projection_matches_frame() -> None:
    rng = np.random.default_rng(1)
    for kind in ("oval", "turn_left"):
        fr = frame_of(kind)
        cor = Corridor(fr, W, 2)
        s = rng.uniform(0.5, fr.length - 0.5, 300)
        d = rng.uniform(-0.25, 0.75, 300)
        xy = np.asarray(fr.xy(s, d))
        s2, d2 = cor.project_near(xy[:, 0], xy[:, 1], s + rng.uniform(-0.25, 0.25, 300))
        np.testing.assert_allclose(d2, d, atol=5e-3)
        np.testing.assert_allclose(cor.gap(s, s2), 0.0, atol=0.05)


def test_predict_along_frame() -> None:
    fr = frame_of("oval")
    ob = predict_along_frame(fr, 2.0, 0.5, 0.3, 10.0, 5.0, 0.1, 0.5, 0.25, "v")
    assert ob.times[0] == 10.0 and abs(ob.times[-1] - 15.0) < 1e-9
    np.testing.assert_allclose(ob.s, 2.0 + 0.3 * (ob.times - 10.0))
    s, d = fr.project(ob.xy[:, 0], ob.xy[:, 1])
    np.testing.assert_allclose(d, 0.5, atol=1e-6)
    c, _ = ob.pose_at(np.array([16.0]))  # beyond the horizon: constant-velocity extrapolation
    assert np.hypot(*(c[0] - ob.xy[-1])) == pytest.approx(0.3, abs=0.02)


def test_validator_detects_overlap() -> None:
    fr = frame_of("straight")
    res = planner_of("straight").plan(ego_state(fr, 3.0, 0.0, 0.556), 0.0, 1, [], None, 0.556)
    # a parked car straddling the lane line half-way through the change
    blocker = predict_along_frame(fr, 4.5, 0.25, 0.0, 0.0, 10.0, 0.1, 0.5, 0.25, "parked")
    cor = Corridor(fr, W, 2)
    assert validate_trajectory(res.trajectory, cor, [], PARAMS) == []
    assert any("overlaps" in p for p in validate_trajectory(res.trajectory, cor, [blocker], PARAMS))


def test_bench_planner_smoke() -> None:
    out = bench_planner(n=6, seed=3, witness=False)
    for key in ("median_ms", "p95_ms", "max_ms", "success_rate", "n", "n_feasible", "refused_infeasible"):
        assert key in out
    assert out["n"] == 6 and out["invalid_ok"] == 0


def test_oracle_witness_and_blocked_case() -> None:
    """The oracle's brute-force witness finds a change on an empty road and none beside a blocking platoon; the
    planner agrees (plans the first, validated independently, and refuses the second)."""
    cfg = PlannerConfig()
    rng = np.random.default_rng(0)
    cases = [oracle.make_case(rng, "straight", PARAMS, cfg) for _ in range(12)]
    empty = next(c for c in cases if not c["obstacles"])
    blocked = next(c for c in cases if c["blocked"])
    cor = Corridor(empty["frame"], W, 2)
    pl = HybridAStar(cor, PARAMS, cfg)
    assert oracle.witness(empty, cor, PARAMS, cfg)
    res = pl.plan(empty["start"], 0.0, empty["target"], [], empty["leader_speed"], empty["v_des"], empty["s_hint"])
    assert res.ok and oracle.validate_trajectory(res.trajectory, cor, [], PARAMS) == []
    assert not oracle.witness(blocked, cor, PARAMS, cfg)
    res = pl.plan(blocked["start"], 0.0, blocked["target"], blocked["obstacles"], blocked["leader_speed"],
                  blocked["v_des"], blocked["s_hint"])
    assert not res.ok


def test_plot_plan(tmp_path) -> None:
    from tprl_sumo.planning.plot import plot_plan

    fr = frame_of("turn_left")
    lead = vehicle(fr, 3.5, 0, 0.278, "lead")
    pl = planner_of("turn_left")
    res = pl.plan(ego_state(fr, 2.5, 0.0, 0.5), 0.0, 1, [lead], 0.278, 0.556)
    out = plot_plan(res, pl.corridor, [lead], tmp_path / "plan.png",
                    tracked_xy=np.stack([res.trajectory.x, res.trajectory.y], 1) if res.ok else None)
    assert out.exists() and out.stat().st_size > 5000
    failed = pl.plan(ego_state(fr, 2.5, 0.0, 0.5), 0.0, 3, [lead], 0.278, 0.556)
    assert plot_plan(failed, pl.corridor, [lead], tmp_path / "failed.png").exists()


def test_budget_is_counted_not_timed() -> None:
    """The default budget counts checked samples: the same request gives the same result and work every time,
    and a budget smaller than a search needs fails with 'timeout' after spending at most that budget."""
    fr = frame_of("straight")
    platoon = [vehicle(fr, s, 1, 0.5, f"p{k}") for k, s in enumerate(np.arange(-4.0, 16.0, 0.6))]
    pl = HybridAStar(Corridor(fr, W, 2), PARAMS, PlannerConfig(work_budget=5000))
    runs = [pl.plan(ego_state(fr, 5.0, 0.0, 0.5), 0.0, 1, platoon, None, 0.556) for _ in range(3)]
    assert {(r.reason, r.work, r.expansions) for r in runs} == {(runs[0].reason, runs[0].work, runs[0].expansions)}
    assert runs[0].reason == "timeout" and 0 < runs[0].work <= 5000 and "work budget" in runs[0].detail
    free = pl.plan(ego_state(fr, 5.0, 0.0, 0.5), 0.0, 1, [], None, 0.556)
    assert free.ok and 0 < free.work <= 5000
    with pytest.raises(ValueError, match="work_budget"):
        PlannerConfig(work_budget=0)
