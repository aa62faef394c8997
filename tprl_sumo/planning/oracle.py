"""The hybrid A* planner's validation oracle: seeded lane-change cases, a brute-force witness, a plan checker.

`tprl bench planner` (`tprl_sumo.bench.planner`) and the planner's tests judge `HybridAStar` with this module,
which shares none of the planner's search or collision code (only its configuration, for the gap rules):

`validate_trajectory(traj, corridor, obstacles)` -- soundness of one plan
    Re-checks a returned trajectory with exact shapely rectangles instead of the planner's covering circles: at
    every sample the ego's body box lies inside the road's lateral range and does not touch (or stays
    `clearance` away from) any obstacle's box at the same time; time increases, the heading is continuous, the
    curvature respects the steering limit, the speed is not negative. An empty list of problems means the plan
    is valid at its samples (`output_dt`), not in between.

`make_case(rng, kind, params, cfg, corridor=None)` -- the situations
    One seeded random lane-change request: on a synthetic reference line (`polyline_frame`: a straight road,
    the oval's curve, 90 deg junction turns) or anywhere along a real map's corridor; ego speed, a slow leader
    at an admissible gap, 0-3 vehicles in the target lane, or (15 %) a platoon alongside that is long enough
    that no gap reaches the ego within the horizon even at `min_speed`. Such a case is infeasible by
    construction (`case["blocked"]`): the planner must refuse it.

`witness(case, corridor, params, cfg)` -- existence of a free lane change
    A brute-force search over a small family of manoeuvres built independently of the planner: keep the lane
    for 0-5 m, then a quintic lateral shift of 1.2-5 m, timed by one of eight speed profiles; each candidate is
    sampled every 0.1 s and checked with shapely against every obstacle with margins stricter than the
    planner's (0.12 m clearance, 3 cm inside the road, the planner's gap rules with a widened lateral band).
    True proves that a free lane change exists, so a refusal on that case is a planner miss; False proves
    nothing (the family is small), which is why success rates are taken over the witness-feasible cases only.

Together: every ok plan passes `validate_trajectory` (no unsafe plan is accepted), the planner succeeds where the
witness found a path (it does not miss easy changes), blocked cases are refused, and no refusal the planner proves
before its search (`PlanResult.refuted_by`) falls on a case the witness solves. This is an empirical, seeded check
over sampled situations, not a proof for every input.
"""

from __future__ import annotations

import math

import numpy as np

from tprl_sumo.geometry import box_corners_array, quintic_step
from tprl_sumo.planning.hybrid_astar import PlannerConfig, Trajectory
from tprl_sumo.planning.road import Corridor, ObstaclePrediction, predict_along_frame
from tprl_sumo.planning.vehicle import VehicleParams
from tprl_sumo.sim.frenet import FrenetFrame

__all__ = ["ego_state_on", "make_case", "polyline_frame", "validate_trajectory", "witness"]


# ============================================================================================== validation
def validate_trajectory(
    traj: Trajectory,
    corridor: Corridor,
    obstacles: list[ObstaclePrediction],
    params: VehicleParams | None = None,
    clearance: float = 0.0,
    road_tol: float = 1e-3,
) -> list[str]:
    """Independent check of a planned trajectory with shapely polygons (not the planner's circle tests).

    At every trajectory sample: the ego's body box lies inside the road's lateral range (corner d within
    [d_min - road_tol, d_max + road_tol]) and is at least `clearance` [m] away from every obstacle's box at the
    same time; along the trajectory time increases, the heading is continuous and the curvature respects the
    steering limit. Returns the list of problems found (empty = valid).
    """
    import shapely

    from tprl_sumo.planning.vehicle import footprint_corners

    p = params if params is not None else VehicleParams()
    problems: list[str] = []
    st = traj.states()
    if np.any(np.diff(traj.t) <= 0):
        problems.append("time not strictly increasing")
    step = np.hypot(np.diff(traj.x), np.diff(traj.y))
    dpsi = np.diff(traj.psi)
    kmax = math.tan(p.max_steer) / p.wheelbase
    if np.any(np.abs(dpsi) > kmax * step + 1e-3):
        problems.append(f"heading jump/curvature above limit: max |dpsi| {np.abs(dpsi).max():.4f} rad")
    if np.any(np.abs(traj.kappa) > kmax + 1e-6):
        problems.append(f"kappa above tan(max_steer)/wheelbase: {np.abs(traj.kappa).max():.3f}")
    if np.any(traj.v < -1e-9):
        problems.append("negative speed")
    corners = footprint_corners(st, p)  # (T, 4, 2)
    s_hint = np.repeat(traj.s, 4)
    _, cd = corridor.project_near(corners[..., 0].ravel(), corners[..., 1].ravel(), s_hint, 0.8, 0.8)
    if cd.min() < corridor.d_min - road_tol or cd.max() > corridor.d_max + road_tol:
        problems.append(f"footprint leaves the road: d in [{cd.min():.3f}, {cd.max():.3f}]")
    ego = shapely.polygons(corners)
    for ob in obstacles:
        c, psi = ob.pose_at(traj.t)
        oc = box_corners_array(c[:, 0], c[:, 1], psi, ob.length, ob.width)
        dist = shapely.distance(ego, shapely.polygons(oc))
        if clearance <= 0.0:
            bad = shapely.intersects(ego, shapely.polygons(oc))
        else:
            bad = dist < clearance
        if np.any(bad):
            k = int(np.argmax(bad))
            problems.append(f"overlaps {ob.vid!r} at t={traj.t[k]:.2f} s (distance {dist[k]:.3f} m)")
    return problems


# ============================================================================================== cases
def polyline_frame(kind: str, rng: np.random.Generator | None = None) -> tuple[FrenetFrame, dict]:
    """Synthetic reference lines (lane 0 centre, 0.5 m lanes): 'straight' (50 m), 'oval' (10 m straights,
    road-centre radius 2.5 m, counter-clockwise, lane 0 outside) and 'turn_left' / 'turn_right' (14 m approach,
    90 deg of road-centre radius 1.2 m, 7 m exit). Returns the frame and the range of start arc lengths [m]."""
    ds = 0.05
    if kind == "straight":  # starts 12-30 m in: room behind for the vehicles that block the target lane
        n = int(50 / ds) + 1
        return FrenetFrame(np.stack([np.linspace(0, 50, n), np.zeros(n)], axis=1), closed=False), {"s_lo": 12.0,
                                                                                          "s_hi": 30.0}
    if kind == "oval":
        r = 2.5 + 0.25  # lane 0 is the outer lane of a counter-clockwise loop
        straight = 10.0
        n_s = int(straight / ds)
        n_a = int(math.pi * r / ds)
        bottom = np.stack([np.linspace(-straight / 2, straight / 2, n_s, endpoint=False), np.full(n_s, -r)], 1)
        a = np.linspace(-math.pi / 2, math.pi / 2, n_a, endpoint=False)
        right = np.stack([straight / 2 + r * np.cos(a), r * np.sin(a)], 1)
        top = np.stack([np.linspace(straight / 2, -straight / 2, n_s, endpoint=False), np.full(n_s, r)], 1)
        left = np.stack([-straight / 2 + r * np.cos(a + math.pi), r * np.sin(a + math.pi)], 1)
        fr = FrenetFrame(np.vstack([bottom, right, top, left]), closed=True)
        # starts from 3 m before the first curve to 2 m into it
        return fr, {"s_lo": straight - 3.0, "s_hi": straight + 2.0}
    if kind in ("turn_left", "turn_right"):
        is_left = kind == "turn_left"
        r = 1.2 + (0.25 if is_left else -0.25)  # lane 0 radius: outside of a left turn, inside of a right turn
        l_in, l_out = 14.0, 7.0
        n_in = int(l_in / ds)
        p_in = np.stack([np.linspace(-l_in, 0, n_in, endpoint=False), np.zeros(n_in)], 1)
        n_a = max(int(0.5 * math.pi * r / ds), 4)
        a = np.linspace(0, 0.5 * math.pi, n_a, endpoint=False)
        sign = 1.0 if is_left else -1.0
        arc = np.stack([r * np.sin(a), sign * r * (1 - np.cos(a))], 1)
        n_out = int(l_out / ds) + 1
        yy = sign * r + sign * np.linspace(0, l_out, n_out)
        p_out = np.stack([np.full(n_out, r), yy], 1)
        fr = FrenetFrame(np.vstack([p_in, arc, p_out]), closed=False)
        # starts from 4 m before the turn to half-way through it
        return fr, {"s_lo": l_in - 4.0, "s_hi": l_in + 0.5 * math.pi * r * 0.5}
    raise ValueError(f"unknown geometry {kind!r}; expected 'straight', 'oval', 'turn_left' or 'turn_right'")


def ego_state_on(frame: FrenetFrame, s: float, d: float, v: float, params: VehicleParams,
                  dpsi: float = 0.0) -> np.ndarray:
    """Rear-axle state whose body centre sits at (s, d) heading along the lane (+ dpsi)."""
    c = np.asarray(frame.xy(s, d))
    psi = float(frame.heading(s)) + dpsi
    back = params.rear_axle_to_centre_dist
    return np.array([c[0] - back * math.cos(psi), c[1] - back * math.sin(psi), psi, v])


def _front_gap_required(cfg: PlannerConfig, v: float, v_other: float, decel: float) -> float:
    return cfg.front_min_gap + cfg.front_time_gap * v + max(v - v_other, 0.0) ** 2 / (2.0 * decel)


def make_case(rng: np.random.Generator, kind: str, params: VehicleParams, cfg: PlannerConfig,
               corridor: Corridor | None = None) -> dict:
    """One random lane-change situation (see the module docstring and `tprl_sumo.bench.planner`): on the
    synthetic geometry `kind`, or anywhere along `corridor` when given (a real map's route)."""
    if corridor is None:
        frame, info = polyline_frame(kind)
        w, n_lanes = 0.5, 2
    else:
        frame, w, n_lanes = corridor.frame, corridor.lane_width, corridor.n_lanes
        if frame.closed:
            info = {"s_lo": 0.0, "s_hi": frame.length}
        else:
            info = {"s_lo": 1.0, "s_hi": max(frame.length - cfg.goal_s_max - 1.0, 1.5)}
    L = params.length
    ego_lane = int(rng.integers(0, n_lanes))
    tgt = ego_lane + (1 if ego_lane == 0 else -1) * (1 if n_lanes > 1 else 0)
    if 0 < ego_lane < n_lanes - 1 and rng.random() < 0.5:
        tgt = ego_lane + 1
    v0 = float(rng.uniform(0.2, 0.6))
    v_des = 0.556
    s_e = float(rng.uniform(info["s_lo"], info["s_hi"]))
    d_e = ego_lane * w + float(rng.uniform(-0.03, 0.03))
    start = ego_state_on(frame, s_e, d_e, v0, params, float(rng.uniform(-0.03, 0.03)))
    horizon = cfg.horizon + 1.0
    obstacles: list[ObstaclePrediction] = []
    leader_speed = None
    occupied: list[tuple[float, int]] = [(s_e, ego_lane)]

    def free(s: float, lane: int) -> bool:
        return all(not (ln == lane and abs(s - s2) < L + 0.15) for s2, ln in occupied)

    decel = min(cfg.decel, params.max_decel)
    if rng.random() < 0.75:  # slow leader in the ego lane
        v_l = float(rng.uniform(0.15, 0.35))
        req = _front_gap_required(cfg, v0, v_l, decel)
        gap = req + 0.02 + float(rng.uniform(0.0, 2.5))
        s_l = s_e + L + gap
        obstacles.append(predict_along_frame(frame, s_l, ego_lane * w, v_l, 0.0, horizon, 0.1, L, 0.25, "leader"))
        occupied.append((s_l, ego_lane))
        leader_speed = v_l
    blocked = rng.random() < 0.15
    if blocked:  # a platoon alongside at the ego's speed, long enough that no gap reaches the ego in the horizon
        v_p = v0
        first = s_e - (v0 - cfg.min_speed) * horizon - float(rng.uniform(2.0, 3.0))
        spacing = L + float(rng.uniform(0.05, 0.2))
        k = 0
        while first + k * spacing < s_e + 12.0:
            s_p = first + k * spacing
            obstacles.append(predict_along_frame(frame, s_p, tgt * w, v_p, 0.0, horizon, 0.1, L, 0.25, f"p{k}"))
            k += 1
    else:
        for j in range(int(rng.integers(0, 4))):
            for _ in range(10):
                s_o = s_e + float(rng.uniform(-4.0, 6.0))
                if free(s_o, tgt):
                    v_o = float(rng.uniform(0.15, 0.7))
                    obstacles.append(predict_along_frame(frame, s_o, tgt * w, v_o, 0.0, horizon, 0.1, L, 0.25,
                                                         f"t{j}"))
                    occupied.append((s_o, tgt))
                    break
    if not frame.closed:
        # (predict_along_frame fills every obstacle's s)
        on_road = [o for o in obstacles if o.s is not None and 0.0 <= float(o.s[0]) <= frame.length]
        if len(on_road) < len(obstacles):
            blocked = False  # the platoon lost its tail at the road's start: waiting may open a gap
        obstacles = on_road
    return {"kind": kind, "frame": frame, "start": start, "target": tgt, "obstacles": obstacles,
            "leader_speed": leader_speed, "v_des": v_des, "blocked": blocked, "s_e": s_e,
            "s_hint": s_e - params.rear_axle_to_centre_dist}


def witness(case: dict, corridor: Corridor, params: VehicleParams, cfg: PlannerConfig) -> bool:
    """Brute-force reference check that a free lane change exists (independent of the planner's search).

    Candidates: keep the lane for a distance (0-5 m), then a quintic lateral shift of 1.2-5 m, timed by one of
    eight speed profiles (constant acceleration +0.3 / 0 / -0.25 / -0.5 m/s^2, and braking for 1.5 or 3 s then
    accelerating again). Each is sampled every 0.1 s and must keep >= 0.12 m from every other vehicle's box
    (shapely), stay 3 cm inside the road, respect the curvature limit, the goal region, the horizon and the
    same gap rules as the planner (with its lateral band widened by 3 cm). True if any candidate passes. (Per
    candidate the gap rules are checked against all vehicles at once before the costlier polygon clearances; the
    verdict does not depend on that order.)
    """
    import shapely

    from tprl_sumo.planning.vehicle import footprint_corners

    start = case["start"]
    v0 = float(start[3])
    v_des = case["v_des"]
    v_top = max(v_des, v0)
    w = corridor.lane_width
    s0a, d0a = corridor.project_near(np.array([start[0]]), np.array([start[1]]), np.array([case["s_hint"]]),
                                     1.0, 1.0)
    s0, d0 = float(s0a[0]), float(d0a[0])
    d_goal = case["target"] * w
    start_lane = int(corridor.lane_index(d0))
    kmax = math.tan(params.max_steer) / params.wheelbase * 0.97
    decel = min(cfg.decel, params.max_decel)
    obs = case["obstacles"]
    back = params.rear_axle_to_centre_dist
    dt = 0.1
    t = np.arange(0.0, cfg.horizon, dt)
    profiles = [(0.3, 99.0, 0.0), (0.0, 99.0, 0.0), (-0.25, 99.0, 0.0), (-0.5, 99.0, 0.0),
                (-0.5, 1.5, 0.3), (-0.5, 3.0, 0.3), (-0.25, 1.5, 0.3), (-0.25, 3.0, 0.3)]
    speeds = []
    for a1, t1, a2 in profiles:
        v = np.empty_like(t)
        vk = v0
        for k in range(len(t)):
            v[k] = vk
            a = a1 if t[k] < t1 else a2
            vk = min(max(vk + a * dt, min(cfg.min_speed, v0)), v_top)
        speeds.append(v)
    arcs = [np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)]) for v in speeds]
    # every vehicle, as arrays over (vehicle, time): centre, route s; per vehicle its route speed, lane band,
    # other-lane flag, half length sum and box polygons
    n_obs = len(obs)
    o_c = np.zeros((n_obs, len(t), 2))
    o_s = np.zeros((n_obs, len(t)))
    o_v, o_blo, o_other, o_half = (np.zeros((n_obs, 1)) for _ in range(4))
    polys = []
    for j, ob in enumerate(obs):
        oc, opsi = ob.pose_at(t)
        o_c[j] = oc
        o_s[j] = np.interp(t, ob.times, ob.s) + (ob.s[-1] - ob.s[-2]) / (ob.times[-1] - ob.times[-2]) * np.maximum(
            t - ob.times[-1], 0.0)
        o_v[j] = float((ob.s[-1] - ob.s[-2]) / (ob.times[-1] - ob.times[-2]))
        lane = corridor.lane_index(float(ob.d[0]))
        o_blo[j] = lane * w - 0.5 * w
        o_other[j] = lane != start_lane
        o_half[j] = 0.5 * (params.length + ob.length)
        polys.append(shapely.polygons(box_corners_array(oc[:, 0], oc[:, 1], opsi, ob.length, ob.width)))
    o_other_b = o_other.astype(bool)
    for D in (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0):
        for Lc in (3.0, 2.25, 4.0, 1.65, 5.0, 1.2):
            s_end = D + Lc
            if s_end > cfg.goal_s_max or s_end < cfg.goal_s_min:
                continue
            # geometry (rear axle) on a fine s grid; curvature and road checks do not depend on timing
            sg = np.arange(0.0, s_end + 1e-9, 0.02)
            tau = np.clip((sg - D) / Lc, 0.0, 1.0)
            dg = d0 + (d_goal - d0) * quintic_step(tau)
            # on the corridor's smoothed reference (SUMO lane shapes have centimetre kinks), shifted so that the
            # path starts exactly at the ego
            pts = corridor.offset_xy(s0 + sg, dg)
            pts = pts + (np.asarray(start[:2]) - pts[0]) * (1.0 - np.clip(sg / max(s_end, 1e-9), 0.0, 1.0))[:, None]
            seg = np.diff(pts, axis=0)
            seg_l = np.hypot(seg[:, 0], seg[:, 1])
            path_l = np.concatenate([[0.0], np.cumsum(seg_l)])
            th = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
            kap = np.diff(th) / np.maximum(0.5 * (seg_l[1:] + seg_l[:-1]), 1e-9)
            if np.abs(np.convolve(kap, np.ones(5) / 5, mode="same")).max() > kmax:  # 0.1 m window
                continue
            psi_g = np.concatenate([[th[0]], 0.5 * (th[1:] + th[:-1]), [th[-1]]])
            st_g = np.stack([pts[:, 0], pts[:, 1], psi_g, np.zeros(len(sg))], axis=1)[::3]
            cg = footprint_corners(st_g, params)
            _, cdg = corridor.project_near(cg[..., 0].ravel(), cg[..., 1].ravel(),
                                           np.repeat(s0 + sg[::3], 4), 0.8, 0.8)
            if cdg.min() < corridor.d_min + 0.03 or cdg.max() > corridor.d_max - 0.03:
                continue
            for v, arc in zip(speeds, arcs):
                if arc[-1] < path_l[-1]:
                    continue  # does not finish within the horizon
                n_t = int(np.searchsorted(arc, path_l[-1])) + 1
                vt = v[:n_t]
                lt = np.minimum(arc[:n_t], path_l[-1])
                sr = np.interp(lt, path_l, sg)
                px = np.interp(lt, path_l, pts[:, 0])
                py = np.interp(lt, path_l, pts[:, 1])
                psi = np.interp(lt, path_l, psi_g)
                dd = np.interp(sr, sg, dg)
                dpsi = psi - np.asarray(corridor.ref_heading(s0 + sr))
                dpsi = np.remainder(dpsi + np.pi, 2 * np.pi) - np.pi
                half_span = np.abs(np.sin(dpsi)) * (params.length / 2) + np.abs(np.cos(dpsi)) * params.width / 2
                dc = dd + back * np.sin(dpsi)
                lo, hi = dc - half_span - 0.03, dc + half_span + 0.03
                cx = px + back * np.cos(psi)
                cy = py + back * np.sin(psi)
                ces = s0 + sr + back * np.cos(dpsi)
                if n_obs:
                    # the gap rules against every vehicle whose lane band the ego's overlaps (all at once)
                    over = (lo < o_blo + w) & (hi > o_blo)  # (vehicles, n_t)
                    if over.any():
                        ds = np.asarray(corridor.gap(ces, o_s[:, :n_t]))
                        req_f = cfg.front_min_gap + cfg.front_time_gap * vt + np.maximum(vt - o_v, 0) ** 2 / (2 * decel)
                        req_r = cfg.rear_min_gap + cfg.rear_time_gap * o_v + np.maximum(o_v - vt, 0) ** 2 / (2 * decel)
                        viol = over & np.where(ds >= 0, ds - o_half < req_f + 0.01,
                                               o_other_b & (-ds - o_half < req_r + 0.01))
                        if viol.any():
                            continue
                    # the clearance to every vehicle within 1.2 m (exact polygons)
                    near = np.hypot(o_c[:, :n_t, 0] - cx, o_c[:, :n_t, 1] - cy) < 1.2
                    if near.any():
                        ego = shapely.polygons(footprint_corners(np.stack([px, py, psi, vt], axis=1), params))
                        if any(np.any(shapely.distance(ego[near[j]], polys[j][:n_t][near[j]]) < 0.12)
                               for j in np.flatnonzero(near.any(axis=1))):
                            continue
                return True
    return False
