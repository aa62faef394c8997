"""`tprl bench mpc`: closed-loop solve time and tracking accuracy of the MPC tracker (`planning.mpc`).

Three model-car scenarios (a lane change from a time-stamped trajectory, a 180 deg curve, a 90 deg junction
turn), simulated with the exact bicycle step; `arc_path` and `lane_change_trajectory` build their references
(the MPC tests use them too).
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from tprl_sumo.geometry import quintic_step
from tprl_sumo.planning.mpc import MPCConfig, MPCTracker, reference_from_path, reference_from_trajectory
from tprl_sumo.planning.vehicle import VehicleParams, step, wrap_angle
from tprl_sumo.sim.frenet import FrenetFrame

__all__ = ["arc_path", "bench_mpc", "lane_change_trajectory"]

FloatArray = NDArray[np.float64]


def arc_path(start_xy: tuple[float, float], psi0: float, pieces: list[tuple[float, float]],
              ds: float = 0.01) -> FloatArray:
    """Dense polyline ``(n, 2)`` of straight/arc pieces ``(length [m], curvature [1/m])`` from a start pose."""
    x, y, psi = float(start_xy[0]), float(start_xy[1]), psi0
    pts = [(x, y)]
    for length, kappa in pieces:
        n = max(1, int(math.ceil(length / ds)))
        h = length / n
        for _ in range(n):
            half = 0.5 * kappa * h
            chord = h * (math.sin(half) / half if half != 0.0 else 1.0)
            x += chord * math.cos(psi + half)
            y += chord * math.sin(psi + half)
            psi += kappa * h
            pts.append((x, y))
    return np.asarray(pts)


def lane_change_trajectory(lateral: float, length: float, speed: float) -> tuple[FloatArray, FloatArray]:
    """Time-stamped ``[x, y, psi, v]`` of a quintic lane change (zero lateral velocity and acceleration at
    both ends) of ``lateral`` [m] over ``length`` [m], at constant ``speed`` [m/s] along the arc."""
    xs = np.arange(-1.0, length + 4.0 + 1e-9, 0.005)
    xi = np.clip(xs / length, 0.0, 1.0)
    ys = lateral * quintic_step(xi)
    path = FrenetFrame(np.column_stack([xs, ys]))
    traj = np.column_stack([path.poses(path.s_nodes), np.full(len(path.s_nodes), speed)])
    return path.s_nodes / speed, traj


def _closed_loop(tracker: MPCTracker, params: VehicleParams, path: FrenetFrame, x_init: FloatArray,
                 duration: float, sim_dt: float, reference: object) -> dict[str, object]:
    """Simulate ``duration`` [s] with exact steps of ``sim_dt``, solving every ``config.period``.

    ``reference(t, state) -> (H+1, 4)``. Lateral error = signed distance of the rear axle from ``path``.
    The state handed to the MPC has its heading wrapped to [-pi, pi) as it would come from SUMO.
    """
    cfg = tracker.config
    every = max(1, int(round(cfg.period / sim_dt)))
    n_steps = int(round(duration / sim_dt))
    x = x_init.copy()
    accel = steer = 0.0
    solve_ms: list[float] = []
    ref_ms: list[float] = []
    lat: list[float] = []
    n_fallback = 0
    max_rate = 0.0
    max_abs_steer = 0.0
    min_v = math.inf
    max_v = 0.0
    for i in range(n_steps):
        if i % every == 0:
            t = i * sim_dt
            meas = x.copy()
            meas[2] = wrap_angle(meas[2])
            t_ref = time.perf_counter()
            ref = reference(t, meas)  # type: ignore[operator]
            ref_ms.append((time.perf_counter() - t_ref) * 1e3)
            sol = tracker.solve(meas, ref, steer)
            solve_ms.append(sol.solve_ms)
            n_fallback += not sol.ok
            max_rate = max(max_rate, abs(sol.steer - steer) / cfg.period)
            accel, steer = sol.accel, sol.steer
            max_abs_steer = max(max_abs_steer, abs(steer))
        x = step(x, accel, steer, sim_dt, params)
        min_v, max_v = min(min_v, x[3]), max(max_v, x[3])
        lat.append(float(path.project(x[0], x[1], extend=True)[1]))
    lat_arr = np.abs(np.asarray(lat))
    settle = min(len(lat_arr) - 1, int(round(2.0 / sim_dt)))  # after the initial offset has been corrected
    return {
        "solve_ms": solve_ms,
        "ref_ms": ref_ms,
        "lateral_rms_m": float(np.sqrt(np.mean(lat_arr**2))),
        "lateral_max_m": float(lat_arr.max()),
        "lateral_max_after_2s_m": float(lat_arr[settle:].max()),
        "n_solves": len(solve_ms),
        "n_fallbacks": n_fallback,
        "max_steer_rate": max_rate,
        "max_abs_steer": max_abs_steer,
        "min_speed": float(min_v),
        "max_speed": float(max_v),
        "final_state": x,
    }


def bench_mpc(seed: int = 0, config: MPCConfig | None = None, params: VehicleParams | None = None,
              sim_dt: float = 0.02) -> dict[str, object]:
    """Closed-loop timing and tracking accuracy of :class:`MPCTracker` on the model-car scenarios.

    Scenarios (0.5 m lanes, rear axle tracked): ``lane_change`` -- 0.5 m quintic lane change over 3 m at
    0.556 m/s from a time-stamped trajectory; ``curve`` -- lane keeping on a 180 deg left curve of radius
    2.5 m at 0.556 m/s (heading crosses +-pi); ``junction`` -- a 90 deg right turn of radius 1.2 m at
    0.278 m/s. ``seed`` draws the initial offset (lateral +-1 cm, heading +-0.02 rad, speed +-5 %).
    Simulation with exact :func:`step` at ``sim_dt`` [s], MPC every ``config.period``. Timings are the
    wall time of :meth:`MPCTracker.solve` (assembly + the QP solver, ``config.solver``); ``reference_ms`` is the
    sampling cost on top.
    """
    prm = params if params is not None else VehicleParams()
    cfg = config if config is not None else MPCConfig()
    rng = np.random.default_rng(seed)
    h, dt = cfg.horizon, cfg.dt
    v_fast, v_slow = 0.556, 0.278

    def perturbed(pose: FloatArray, speed: float) -> FloatArray:
        off = rng.uniform(-0.01, 0.01)
        dpsi = rng.uniform(-0.02, 0.02)
        return np.array([pose[0] - off * math.sin(pose[2]), pose[1] + off * math.cos(pose[2]),
                         pose[2] + dpsi, speed * rng.uniform(0.95, 1.05)])

    scenarios: dict[str, dict[str, object]] = {}

    # (a) lane change from a time-stamped trajectory
    t_lc, traj_lc = lane_change_trajectory(0.5, 3.0, v_fast)
    path_lc = FrenetFrame(traj_lc[:, :2])
    tracker = MPCTracker(prm, cfg)
    scenarios["lane_change"] = _closed_loop(
        tracker, prm, path_lc, perturbed(traj_lc[0], v_fast), duration=(path_lc.length - 2.0) / v_fast,
        sim_dt=sim_dt, reference=lambda t, x: reference_from_trajectory(t_lc, traj_lc, t, dt, h))

    # (b) curve, lane keeping: reference starts at the ego's projection on the lane centre
    path_c = FrenetFrame(arc_path((0.0, 0.0), math.pi / 2, [(1.0, 0.0), (math.pi * 2.5, 1 / 2.5), (2.0, 0.0)]))
    tracker = MPCTracker(prm, cfg)
    start_c = np.array([*path_c.pose_at(0.0), v_fast])
    scenarios["curve"] = _closed_loop(
        tracker, prm, path_c, perturbed(start_c, v_fast), duration=(path_c.length - 1.0) / v_fast, sim_dt=sim_dt,
        reference=lambda t, x: reference_from_path(path_c, path_c.project(x[0], x[1], extend=True)[0], v_fast, dt, h))

    # (c) 90 deg junction turn (right), slow
    path_j = FrenetFrame(arc_path((0.0, 0.0), 0.0, [(1.0, 0.0), (math.pi / 2 * 1.2, -1 / 1.2), (1.5, 0.0)]))
    tracker = MPCTracker(prm, cfg)
    start_j = np.array([*path_j.pose_at(0.0), v_slow])
    scenarios["junction"] = _closed_loop(
        tracker, prm, path_j, perturbed(start_j, v_slow), duration=(path_j.length - 0.5) / v_slow, sim_dt=sim_dt,
        reference=lambda t, x: reference_from_path(path_j, path_j.project(x[0], x[1], extend=True)[0], v_slow, dt, h))

    all_ms = np.concatenate([np.asarray(sc["solve_ms"]) for sc in scenarios.values()])
    all_ref = np.concatenate([np.asarray(sc["ref_ms"]) for sc in scenarios.values()])
    per: dict[str, dict[str, float | int]] = {}
    for name, sc in scenarios.items():
        ms = np.asarray(sc["solve_ms"])
        per[name] = {
            "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max()),
            "lateral_rms_m": sc["lateral_rms_m"], "lateral_max_m": sc["lateral_max_m"],  # type: ignore[dict-item]
            "lateral_max_after_2s_m": sc["lateral_max_after_2s_m"],  # type: ignore[dict-item]
            "n_solves": sc["n_solves"], "n_fallbacks": sc["n_fallbacks"],  # type: ignore[dict-item]
            "max_steer_rate": sc["max_steer_rate"], "max_abs_steer": sc["max_abs_steer"],  # type: ignore[dict-item]
            "min_speed": sc["min_speed"], "max_speed": sc["max_speed"],  # type: ignore[dict-item]
        }
    # lateral figures over all scenarios (rms of the per-scenario rms: each scenario weighs the same)
    lat_rms = [scenarios[k]["lateral_rms_m"] for k in scenarios]
    return {
        "median_ms": float(np.median(all_ms)),
        "p95_ms": float(np.percentile(all_ms, 95)),
        "max_ms": float(all_ms.max()),
        "reference_median_ms": float(np.median(all_ref)),
        "lateral_rms_m": float(np.sqrt(np.mean(np.square(lat_rms)))),
        "lateral_max_m": float(max(sc["lateral_max_m"] for sc in scenarios.values())),  # type: ignore[type-var]
        "lateral_max_after_2s_m": float(max(sc["lateral_max_after_2s_m"]  # type: ignore[type-var]
                                            for sc in scenarios.values())),
        "lane_width_m": 0.5,
        "n_solves": int(all_ms.size),
        "n_fallbacks": int(sum(sc["n_fallbacks"] for sc in scenarios.values())),  # type: ignore[misc]
        "horizon": h, "mpc_dt_s": dt, "control_period_s": cfg.period, "sim_dt_s": sim_dt, "seed": seed,
        "scenarios": per,
    }
