"""Drawing of one planned lane change (for debugging and the docs): road, lanes, plan, predictions, tracking.

Uses matplotlib's Agg backend (no display needed). `tprl plot plan` calls `plot_plan`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tprl_sumo.geometry import box_corners_array
from tprl_sumo.planning.road import Corridor, ObstaclePrediction
from tprl_sumo.planning.vehicle import VehicleParams, footprint_corners

__all__ = ["plot_plan"]


def plot_plan(
    result,
    corridor: Corridor,
    obstacles: list[ObstaclePrediction],
    path_png: str | Path,
    tracked_xy: np.ndarray | None = None,
    params: VehicleParams | None = None,
    n_snapshots: int = 5,
    margin: float = 1.5,
) -> Path:
    """Draw `result` (a `PlanResult`) on its corridor and save it as a PNG.

    Shows the road boundaries (solid) and lane lines (dashed), the planned rear-axle path coloured by speed
    with the ego footprint at `n_snapshots` times, every obstacle's predicted footprint at the same times
    (fading with time), and `tracked_xy` (N, 2) [m] — e.g. the path the MPC actually drove — if given. A failed
    plan shows its start state (when known) and the reason in the title. Returns the written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    p = params if params is not None else VehicleParams()
    traj = getattr(result, "trajectory", None)
    start = getattr(result, "start_state", None)
    fig, ax = plt.subplots(figsize=(9, 5), dpi=120)
    # ---- road
    for k in range(corridor.n_lanes + 1):
        d = corridor.d_min + k * corridor.lane_width
        xy = corridor.boundary_xy(d)
        edge = k in (0, corridor.n_lanes)
        ax.plot(xy[:, 0], xy[:, 1], color="0.2" if edge else "0.55", lw=1.4 if edge else 0.9,
                ls="-" if edge else "--", zorder=1)
    # ---- times of the snapshots
    if traj is not None and len(traj) > 1:
        times = np.linspace(traj.t[0], traj.t[-1], n_snapshots)
    else:
        t0 = float(getattr(result, "t0", 0.0) or 0.0)
        times = t0 + np.linspace(0.0, 5.0, n_snapshots)
    # ---- obstacles (fading predicted footprints)
    cmap_obs = plt.get_cmap("tab10")
    for j, ob in enumerate(obstacles):
        col = cmap_obs(j % 10)
        cen, psi = ob.pose_at(times)
        for q, corners in enumerate(box_corners_array(cen[:, 0], cen[:, 1], psi, ob.length, ob.width)):
            alpha = 0.75 * (1.0 - q / max(len(times), 1)) + 0.1
            ax.add_patch(Polygon(corners, closed=True, fc=col, ec="k", lw=0.4, alpha=alpha, zorder=3))
        ax.annotate(ob.vid, cen[0], fontsize=7, ha="center", va="center", zorder=6)
    # ---- plan
    region = []
    if traj is not None:
        sc = ax.scatter(traj.x, traj.y, c=traj.v, cmap="viridis", s=6, zorder=4)
        fig.colorbar(sc, ax=ax, label="planned speed [m/s]", shrink=0.8)
        st = traj.sample(times)
        for q, row in enumerate(st):
            corners = footprint_corners(row, p)
            ax.add_patch(Polygon(corners, closed=True, fill=False, ec="crimson", lw=1.0,
                                 alpha=0.9 - 0.6 * q / max(len(st), 1), zorder=5))
        region.append(np.stack([traj.x, traj.y], axis=1))
    elif start is not None:
        ax.add_patch(Polygon(footprint_corners(np.asarray(start, dtype=float), p), closed=True, fill=False,
                             ec="crimson", lw=1.2, zorder=5))
        region.append(np.asarray(start, dtype=float)[None, :2])
    if tracked_xy is not None:
        tr = np.asarray(tracked_xy, dtype=float).reshape(-1, 2)
        ax.plot(tr[:, 0], tr[:, 1], color="darkorange", lw=1.5, label="tracked", zorder=6)
        region.append(tr)
        ax.legend(loc="upper right", fontsize=8)
    for ob in obstacles:
        cen, _ = ob.pose_at(times)
        region.append(cen)
    # ---- framing and title
    if region:
        pts = np.vstack(region)
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    reason = getattr(result, "reason", "?")
    ms = getattr(result, "plan_ms", float("nan"))
    title = f"plan: {reason} ({ms:.1f} ms, {getattr(result, 'expansions', 0)} expansions)"
    if traj is not None:
        title += f", {traj.duration:.1f} s"
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.25)
    out = Path(path_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
