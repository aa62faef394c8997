"""`tprl scenario show`: a top-down picture of a scenario (matplotlib, no display) to check what a file says.

Drawn from the `.net.xml` with sumolib: every lane at its true width (junction lanes lighter), each distinct
route along its lane-0 centre line through the junctions it uses, every vehicle's footprint at its departure
(front bumper at `depart_pos` on its depart lane) labelled with its id, depart time and lane, and a scale bar.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

from tprl_sumo.atomic import atomic_write_bytes
from tprl_sumo.geometry import box_corners
from tprl_sumo.scenario import Scenario, VehicleSpec

__all__ = ["draw_scenario", "scale_bar_length"]

ROUTE_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")
ROLE_COLOURS = {"target": "#1f5fbf", "ego": "#ff8c00"}


def scale_bar_length(extent: float) -> float:
    """A round length [m] (1, 2 or 5 x 10^n) of about a fifth of `extent` [m], for the scale bar."""
    if extent <= 0:
        return 1.0
    raw = extent / 5.0
    base = 10.0 ** math.floor(math.log10(raw))
    return max(m * base for m in (1.0, 2.0, 5.0) if m * base <= raw)


def _lane_patch(ax: Any, shape: list[tuple[float, float]], width: float, colour: str, z: int) -> None:
    from matplotlib.patches import Polygon as MplPolygon
    from shapely.geometry import LineString

    if len(shape) < 2:
        return
    geom = LineString(shape).buffer(width / 2, cap_style="flat", join_style="round")
    for g in getattr(geom, "geoms", [geom]):
        ax.add_patch(MplPolygon(list(g.exterior.coords), closed=True, fc=colour, ec="none", zorder=z))


def _route_line(net: Any, v: VehicleSpec) -> list[tuple[float, float]]:
    """Lane-0 centre line of the route (one lap for a loop), through the junction lanes between its edges."""
    pts: list[tuple[float, float]] = []
    edges = list(v.route) + ([v.route[0]] if v.loop else [])
    for a, b in zip(edges, edges[1:] + [None]):
        lane = net.getEdge(a).getLane(0)
        pts += [p[:2] for p in lane.getShape()]
        if b is None:
            continue
        conns = net.getEdge(a).getOutgoing().get(net.getEdge(b), [])
        conns = sorted(conns, key=lambda c: (c.getFromLane().getIndex(), c.getToLane().getIndex()))
        if conns and conns[0].getViaLaneID():
            pts += [p[:2] for p in net.getLane(conns[0].getViaLaneID()).getShape()]
    return pts


def _depart_pose(net: Any, v: VehicleSpec) -> tuple[float, float, float]:
    """Front bumper x, y [m] and heading [rad, CCW from +x] of a vehicle at its departure."""
    from sumolib import geomhelper

    shape = [p[:2] for p in net.getEdge(v.route[0]).getLane(v.lane).getShape()]
    x, y = geomhelper.positionAtShapeOffset(shape, v.depart_pos)
    psi = geomhelper.rotationAtShapeOffset(shape, v.depart_pos)
    return float(x), float(y), float(psi)


def draw_scenario(sc: Scenario, out: str | Path, dpi: int = 130) -> Path:
    """Draw `sc` into the PNG `out` (written atomically); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import sumolib
    from matplotlib.patches import Polygon as MplPolygon

    net = sumolib.net.readNet(str(sc.net_file), withInternal=True)
    xs = [p[0] for e in net.getEdges() for ln in e.getLanes() for p in ln.getShape()]
    ys = [p[1] for e in net.getEdges() for ln in e.getLanes() for p in ln.getShape()]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    aspect = (y1 - y0 + 1e-9) / (x1 - x0 + 1e-9)
    fig, ax = plt.subplots(figsize=(10, max(4.0, min(12.0, 10 * aspect + 1.5))))
    try:
        for e in net.getEdges():
            internal = e.getFunction() == "internal"
            for ln in e.getLanes():
                colour = "#dddddd" if internal else ("#8c8c8c" if ln.getIndex() % 2 == 0 else "#a8a8a8")
                _lane_patch(ax, [p[:2] for p in ln.getShape()], ln.getWidth(), colour, 1 if internal else 2)
        routes: dict[tuple[str, ...], list[str]] = {}
        for v in sc.vehicles:
            routes.setdefault(v.route, []).append(v.id)
        first_of = {r: next(v for v in sc.vehicles if v.route == r) for r in routes}
        for k, (r, ids) in enumerate(routes.items()):
            pts = _route_line(net, first_of[r])
            name = first_of[r].route_name or f"{len(r)} edges"
            ax.plot([p[0] for p in pts], [p[1] for p in pts], color=ROUTE_COLOURS[k % len(ROUTE_COLOURS)], lw=1.6,
                    alpha=0.85, zorder=3, label=f"route {name}{' (loop)' if first_of[r].loop else ''}: "
                                                f"{', '.join(ids)}")
        lane_w = min(ln.getWidth() for e in net.getEdges() if e.getFunction() != "internal" for ln in e.getLanes())
        spots: dict[tuple[str, int, float], list[VehicleSpec]] = {}  # vehicles departing at one place
        for v in sc.vehicles:
            spots.setdefault((v.route[0], v.lane, round(v.depart_pos, 3)), []).append(v)
        for (_, lane, _), group in spots.items():
            for v in group:
                fx, fy, psi = _depart_pose(net, v)
                corners = box_corners(fx, fy, psi, v.length, v.width, back=v.length)
                ax.add_patch(MplPolygon(corners, closed=True, fc=ROLE_COLOURS.get(v.role, "k"), ec="black",
                                        lw=0.6, alpha=0.8, zorder=5))
            nx, ny = -math.sin(psi), math.cos(psi)
            off = max(1.5 * lane_w, 0.05 * max(x1 - x0, y1 - y0)) * (lane + 1.5)
            text = "\n".join(f"{v.id}: t={v.depart_time:g} s, lane {v.lane}" for v in group)
            ax.annotate(text, xy=(fx, fy), xytext=(fx + nx * off, fy + ny * off), fontsize=7, ha="center",
                        va="center", zorder=6, arrowprops=dict(arrowstyle="-", color="black", lw=0.5),
                        bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.8))
        pad = 0.06 * max(x1 - x0, y1 - y0) + 2 * lane_w
        ax.set_xlim(x0 - pad, x1 + pad)
        ax.set_ylim(y0 - pad, y1 + pad)
        bar = scale_bar_length(x1 - x0)
        bx, by = x0 - pad + 0.04 * (x1 - x0 + 2 * pad), y0 - pad + 0.04 * (y1 - y0 + 2 * pad)
        ax.plot([bx, bx + bar], [by, by], color="black", lw=3, solid_capstyle="butt", zorder=7)
        ax.text(bx + bar / 2, by + 0.015 * (y1 - y0 + 2 * pad), f"{bar:g} m", ha="center", va="bottom", fontsize=9,
                zorder=7)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{sc.name}: net {sc.net_file.name}, {len(sc.targets)} target(s) (blue), "
                     f"{len(sc.egos)} ego(s) (orange) at departure", fontsize=10)
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    path = Path(out)
    atomic_write_bytes(path, buf.getvalue())
    return path
