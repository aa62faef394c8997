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
from tprl_sumo.planning import hybrid_astar, oracle
from tprl_sumo.planning.commands import Refusal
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
    # this blocked case is refused before the search by default (test_proof_*); without the proof the search
    # itself runs into the budget, which is what this test is about
    pl = HybridAStar(Corridor(fr, W, 2), PARAMS, PlannerConfig(work_budget=5000, prove_refusals=False))
    runs = [pl.plan(ego_state(fr, 5.0, 0.0, 0.5), 0.0, 1, platoon, None, 0.556) for _ in range(3)]
    assert {(r.reason, r.work, r.expansions) for r in runs} == {(runs[0].reason, runs[0].work, runs[0].expansions)}
    assert runs[0].reason == "timeout" and 0 < runs[0].work <= 5000 and "work budget" in runs[0].detail
    free = pl.plan(ego_state(fr, 5.0, 0.0, 0.5), 0.0, 1, [], None, 0.556)
    assert free.ok and 0 < free.work <= 5000
    with pytest.raises(ValueError, match="work_budget"):
        PlannerConfig(work_budget=0)


# ------------------------------------------------------------------------------------------------ proven refusals
def _map_corridors() -> dict[str, Corridor]:
    """The real maps' ego routes, as `tprl bench planner` uses them."""
    from tprl_sumo import scenario
    from tprl_sumo.planning.driver import corridor_for
    from tprl_sumo.scenario import TEST_SCENARIO, TRAIN_SCENARIO
    from tprl_sumo.sim.route import route_geometry

    out = {}
    for path in (TRAIN_SCENARIO, TEST_SCENARIO):
        sc = scenario.load(path)
        ego = sc.egos[0]
        out[sc.net] = corridor_for(route_geometry(str(sc.net_file), ego.route, ego.loop))
    return out


@cache
def oracle_cases() -> tuple[dict[str, Corridor], list[tuple[str, str, dict]]]:
    """(corridors, [(set, kind, case)]): the 240 cases of `tprl bench planner` (seed 0, both maps) and 120 more
    seeded ones on the synthetic geometries (the bench's default kinds)."""
    cfg = PlannerConfig()
    cors = _map_corridors()
    out = []
    rng = np.random.default_rng(0)
    kinds = tuple(cors)
    for i in range(240):
        kind = kinds[i % len(kinds)]
        out.append(("bench", kind, oracle.make_case(rng, kind, PARAMS, cfg, cors[kind])))
    rng = np.random.default_rng(7)
    synthetic = ("straight", "oval", "turn_left", "straight", "oval", "turn_right")
    for i in range(120):
        kind = synthetic[i % len(synthetic)]
        case = oracle.make_case(rng, kind, PARAMS, cfg)
        cors.setdefault(kind, Corridor(case["frame"], W, 2))
        out.append(("synthetic", kind, case))
    return cors, out


@cache
def oracle_planners(prove: bool = True) -> dict[str, HybridAStar]:
    cors, _ = oracle_cases()
    return {k: HybridAStar(c, PARAMS, PlannerConfig(prove_refusals=prove)) for k, c in cors.items()}


def plan_case(pl: HybridAStar, case: dict) -> PlanResult:
    return pl.plan(case["start"], 0.0, case["target"], case["obstacles"], case["leader_speed"], case["v_des"],
                   case["s_hint"])


@cache
def oracle_results() -> list[PlanResult]:
    _, cases = oracle_cases()
    pls = oracle_planners()
    return [plan_case(pls[kind], case) for _, kind, case in cases]


def test_proof_refuses_every_blocked_case_and_no_solvable_one() -> None:
    """Every blocked-by-construction case (the bench's 43 and the synthetic ones) is refused before the search
    (no work spent); no refuted case is solvable: the oracle's witness finds no free lane change and the search
    itself (without the proof, full budget) finds no plan either."""
    cors, cases = oracle_cases()
    search = oracle_planners(False)
    n_blocked = n_refuted = 0
    for (which, kind, case), res in zip(cases, oracle_results()):
        if case["blocked"]:
            n_blocked += 1
            assert res.refuted_by == "target lane gap", (which, kind, res.reason, res.detail)
        if res.refuted_by:
            n_refuted += 1
            assert not res.ok and res.reason == Refusal.NO_PATH and res.work == 0 and res.expansions == 0
            assert res.trajectory is None and "never has a gap" in res.detail
            assert not oracle.witness(case, cors[kind], PARAMS, search[kind].config), (which, kind)
            assert not plan_case(search[kind], case).ok, (which, kind)
    assert n_blocked >= 43 + 10 and n_refuted >= n_blocked


def test_proof_assumptions_hold_at_the_end_of_every_plan() -> None:
    """Where the proof assumes an accepted plan ends, every plan found does: its last sample's body centre and
    rear axle lie in the assumed ranges, the rear axle could get there by then, and no target-lane vehicle's
    forbidden interval contains the centre (margins measured on the returned trajectories)."""
    cors, cases = oracle_cases()
    pls = oracle_planners()
    checked = 0
    for (_, kind, case), res in zip(cases, oracle_results()):
        if not res.ok:
            continue
        pl, cor, tr = pls[kind], cors[kind], res.trajectory
        S, st = pl._setup(case["start"], 0.0, case["target"], case["obstacles"], case["leader_speed"], case["v_des"],
                          case["s_hint"], 0.0)
        g = pl._goal_gaps(S, case["target"], st[3])
        if g is None:
            continue
        c = pl._centre_lon
        sr, _ = cor.project_near(tr.x[-1:], tr.y[-1:], tr.s[-1:])
        sc, _ = cor.project_near(tr.x[-1:] + c * np.cos(tr.psi[-1:]), tr.y[-1:] + c * np.sin(tr.psi[-1:]),
                                 tr.s[-1:] + c)
        x_r, x_c = float(cor.gap(S.s_start, sr[0])), float(cor.gap(S.s_start, sc[0]))
        k = min(int((tr.t[-1] - 0.0) / S.obs.dt), S.obs.K - 2)
        assert -0.1 <= x_c - x_r <= g.lead
        assert pl.config.goal_s_min - 0.1 <= x_r <= pl.config.goal_s_max + 0.1
        assert g.lo <= x_c <= g.hi
        assert g.need(x_c) <= g.path[k] and g.free[k] and g.first[k] <= x_c
        assert not np.any((g.iv_lo[k] < x_c) & (x_c < g.iv_hi[k]))
        checked += 1
    assert checked > 250


def test_proof_keeps_every_plan_of_the_search() -> None:
    """The proof only ends searches that could not succeed: with and without it the same plans (same work and
    trajectory) on every case the search solves, the same refusals where it does not refute."""
    _, cases = oracle_cases()
    search = oracle_planners(False)
    for (_, kind, case), res in list(zip(cases, oracle_results()))[::3]:
        if res.refuted_by:
            continue
        again = plan_case(search[kind], case)
        assert (again.ok, again.reason, again.work, again.expansions) == (res.ok, res.reason, res.work,
                                                                          res.expansions)
        if res.ok:
            np.testing.assert_array_equal(again.trajectory.states(), res.trajectory.states())


#: recorded with the planner before the proof and the speed work (issue 12): bench case index, reason, work,
#: expansions, trajectory samples, last t, x, y, sum of x
RECORDED = [
    (0, "ok", 1825, 0, 112, 5.5031819712416175, -0.609383350855486, -2.7499999999999996, -234.349639188904),
    (1, "ok", 1825, 0, 113, 5.594529642261211, 0.7499999999999992, 1.1103193158317461, 56.21910627247972),
    (2, "ok", 1825, 0, 89, 4.39513609773301, -1.6792492721418721, -2.2500000000000013, -254.11881365555047),
    (3, "ok", 1825, 0, 132, 6.518132959968765, -5.261655691549324, -2.304332262257578, -610.7604215733629),
    (4, "ok", 1825, 0, 107, 5.260268317585353, 6.002080110665718, 2.554471920671293, 730.8309024542475),
    (5, "ok", 1825, 0, 173, 8.571574787080232, 3.763890286335762, 4.33956802026757, 477.62130153992746),
    (6, "ok", 1825, 0, 115, 5.6758095503538835, 5.476823220384558, -2.700712369329631, 452.90813237982604),
    (7, "ok", 1825, 0, 144, 7.140567059593414, 0.250000000000003, -1.0681008486749393, 78.76033018692468),
    (9, "ok", 1825, 0, 108, 5.338700911900867, 5.229047362684704, 3.4123696709058895, 436.8569083148781),
    (11, "ok", 1825, 0, 70, 3.434455292359942, 4.106447692150116, -4.70411884416744, 316.77846828466306),
    (12, "ok", 5290, 0, 109, 5.362573954943618, -7.709376196862499, -0.43426944896096265, -776.6158310095212),
    (13, "ok", 1825, 0, 196, 9.71076829563637, 3.9651297179328786, -4.156168289746634, 989.2217366678019),
    (14, "ok", 1825, 0, 170, 8.419642605085517, 7.042660547038068, -0.9288351112468332, 1064.8504973603372),
    (15, "ok", 1825, 0, 264, 13.128855531655296, 0.25, -1.1572741538690339, 207.94421400466138),
    (26, "ok", 5290, 0, 254, 12.618736487446881, 4.618513262488693, 2.250025556732189, 1668.6822041130927),
    (39, "ok", 3484, 0, 174, 8.606733989668843, -5.245427330984038, -3.3871087494929903, -585.3585139381839),
    (41, "ok", 7243, 0, 272, 13.515677165351574, -3.4926659088581067, 5.176062909971308, -1331.267830029983),
    (49, "ok", 5290, 0, 279, 13.867668304756132, 0.7500000000000002, -1.3503105743737025, 89.79513534787998),
    (50, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (60, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (68, "ok", 5290, 0, 286, 14.207994530366516, 3.572208184780461, -2.75, 266.9495357700939),
    (80, "ok", 9322, 0, 183, 9.099901102520098, -2.8432112396657447, 2.75, -64.82034171099872),
    (81, "ok", 5290, 0, 288, 14.307284380345541, -1.726638526488758, 0.7742636973923402, -117.74859805509412),
    (82, "ok", 3484, 0, 120, 5.941590215612546, -3.1018543711095705, 2.75, -191.80156137134728),
    (87, "ok", 3484, 0, 137, 6.760444248587507, 3.797812086328469, -4.956122308763949, 654.3283049069084),
    (101, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (118, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (161, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (167, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (182, "ok", 16951, 5, 153, 7.581945436471862, 6.111319590026022, 2.5086516300448825, 1050.970449946879),
    (192, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
    (197, "ok", 25537, 29, 250, 12.418734695220081, 2.0498428801202193, 0.24754872841854614, 1029.7329901511573),
    (213, "timeout", 29830, 41, 0, 0.0, 0.0, 0.0, 0.0),
]


@pytest.mark.parametrize("i,reason,work,expansions,n,t_end,x_end,y_end,x_sum", RECORDED)
def test_same_plans_as_recorded(i, reason, work, expansions, n, t_end, x_end, y_end, x_sum) -> None:
    """The search finds the plans it found before the proof and the vectorisation (same counted work, same
    trajectory within 1e-9 m), and the cases it could not solve still end with the same budget spent."""
    _, cases = oracle_cases()
    which, kind, case = cases[i]
    assert which == "bench"
    res = oracle_results()[i]
    assert (res.reason, res.work, res.expansions) == (reason, work, expansions)
    if res.ok:
        tr = res.trajectory
        assert len(tr) == n
        np.testing.assert_allclose([tr.t[-1], tr.x[-1], tr.y[-1], tr.x.sum()], [t_end, x_end, y_end, x_sum],
                                   rtol=0, atol=1e-9)


def test_proof_goal_beyond_the_road_end() -> None:
    """On an open road the plan's goal region must lie on the road: a change commanded too close to its end is
    refused at once."""
    fr = frame_of("straight")
    pl = HybridAStar(Corridor(fr, W, 2), PARAMS, PlannerConfig())
    res = pl.plan(ego_state(fr, fr.length - 0.5, 0.0, 0.5), 0.0, 1, [], None, 0.556)
    assert not res.ok and res.reason == "no path" and res.refuted_by == "goal off road" and res.work == 0
    res = HybridAStar(Corridor(fr, W, 2), PARAMS, PlannerConfig(prove_refusals=False)).plan(
        ego_state(fr, fr.length - 0.5, 0.0, 0.5), 0.0, 1, [], None, 0.556)
    assert not res.ok


def test_blocked_platoon_is_refused_before_the_search() -> None:
    fr = frame_of("straight")
    platoon = [vehicle(fr, s, 1, 0.5, f"p{k}") for k, s in enumerate(np.arange(-4.0, 16.0, 0.6))]
    res = HybridAStar(Corridor(fr, W, 2), PARAMS, PlannerConfig()).plan(ego_state(fr, 5.0, 0.0, 0.5), 0.0, 1,
                                                                        platoon, None, 0.556)
    assert not res.ok and res.reason == Refusal.NO_PATH and res.refuted_by == "target lane gap"
    assert res.work == 0 and res.expansions == 0 and res.shots == 0


def test_counted_work_is_deterministic_and_independent_of_the_clock(monkeypatch) -> None:
    """Same request, same result and same counted work, also when the clock runs 50 ms per reading (a loaded
    machine): a proven refusal, a search that spends its budget, a plan found after expansions."""
    _, cases = oracle_cases()
    pls, search = oracle_planners(), oracle_planners(False)
    blocked = next(i for i, (_, _, c) in enumerate(cases) if c["blocked"])
    expanded = next(i for i, r in enumerate(oracle_results()) if r.ok and r.expansions > 0)
    timeout = next(i for i, r in enumerate(oracle_results()) if r.reason == "timeout")

    def signature(pl: HybridAStar, i: int) -> tuple:
        r = plan_case(pl, cases[i][2])
        traj = None if r.trajectory is None else r.trajectory.states().tobytes()
        return r.ok, str(r.reason), r.refuted_by, r.work, r.expansions, r.shots, traj

    def both(i: int) -> tuple:
        kind = cases[i][1]
        return signature(pls[kind], i), signature(search[kind], i)

    runs = [both(i) for i in (blocked, expanded, timeout)]
    assert [both(i) for i in (blocked, expanded, timeout)] == runs
    clock = iter(np.arange(0.0, 1e6, 0.05))
    monkeypatch.setattr(hybrid_astar.time, "perf_counter", lambda: float(next(clock)))
    assert [both(i) for i in (blocked, expanded, timeout)] == runs
    (proof, searched), (found, found_again), (spent, spent_again) = runs
    assert proof[2] == "target lane gap" and proof[3] == 0 and searched[1] == "timeout" and searched[3] > 0
    assert found == found_again and found[0] and found[4] > 0
    assert spent == spent_again and spent[1] == "timeout" and spent[3] <= PlannerConfig().work_budget


def test_obstacle_table_vectorised_equals_one_vehicle_at_a_time(monkeypatch) -> None:
    """The obstacle table built for all vehicles at once is bit for bit the one built vehicle by vehicle."""
    _, cases = oracle_cases()
    pls = oracle_planners()

    def tables() -> list:
        out = []
        for _, kind, case in cases[::4]:
            S, _ = pls[kind]._setup(case["start"], 0.0, case["target"], case["obstacles"], case["leader_speed"],
                                    case["v_des"], case["s_hint"], 0.0)
            out.append([a.tobytes() for a in S.obs.col] + [S.obs.hx.tobytes(), S.obs.reach.tobytes()])
        return out

    fast = tables()

    def one_by_one(self, obs, times, tg, t0, x0, y0, s0, v_hi, reach_extra, t_end):
        tracks = [self._track(ob, tg, t0, x0, y0, s0, v_hi, reach_extra, t_end) for ob in obs]
        sel = [i for i, tr in enumerate(tracks) if tr is not None]
        if not sel:
            return [], np.zeros((0, len(tg)))
        return sel, np.concatenate([np.stack([tracks[i][j] for i in sel]) for j in range(5)])

    monkeypatch.setattr(HybridAStar, "_tracks_along", one_by_one)
    assert tables() == fast
