#!/usr/bin/env python3
"""Top-down drawings of the built-in nets, read from the built ``.net.xml`` with sumolib.

    python tools/draw_nets.py                 # writes docs/img/oval.png and docs/img/crossroad.png
    python tools/draw_nets.py --out /tmp/img crossroad

Lanes are drawn at their true width (shapely buffers of the lane centre lines), internal (junction) lanes lighter,
lane 0 darker than lane 1, direction arrows on every edge. On the crossroad the ``test`` route is drawn along lane 0
and its segments (route edges) are numbered 1..n in driving order, as in the table of ``sumo_nets/README.md``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import sumolib
from matplotlib.patches import Polygon as MplPolygon
from shapely.geometry import LineString

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tprl_sumo import nets

REPO = Path(__file__).resolve().parent.parent
COL_LANE = {0: "#8c8c8c", 1: "#b4b4b4"}
COL_INTERNAL = "#dcdcdc"
COL_ROUTE = "#d62728"


def _poly(ax, shape, width, color, z):
    if len(shape) < 2:
        return
    geom = LineString(shape).buffer(width / 2, cap_style="flat", join_style="round")
    for g in getattr(geom, "geoms", [geom]):
        ax.add_patch(MplPolygon(list(g.exterior.coords), closed=True, fc=color, ec="none", zorder=z))


def _point_at(shape, frac):
    ls = LineString(shape)
    p = ls.interpolate(frac * ls.length)
    q = ls.interpolate(min(ls.length, frac * ls.length + 0.05))
    r = ls.interpolate(max(0.0, frac * ls.length - 0.05))
    return p.x, p.y, math.atan2(q.y - r.y, q.x - r.x)


def draw(name: str, out: Path, route_name: str | None = None) -> Path:
    net = sumolib.net.readNet(str(nets.net_path(name)), withInternal=True)
    fig, ax = plt.subplots(figsize=(9, 9) if name == "crossroad" else (11, 5.5))
    normal = [e for e in net.getEdges() if e.getFunction() != "internal"]
    for e in net.getEdges():
        internal = e.getFunction() == "internal"
        for ln in e.getLanes():
            sh = [p[:2] for p in ln.getShape()]
            _poly(ax, sh, ln.getWidth(), COL_INTERNAL if internal else COL_LANE[ln.getIndex() % 2],
                  1 if internal else 2)
            if not internal and ln.getIndex() == 1:  # dashed divider between lane 0 and lane 1
                div = LineString(sh).offset_curve(-ln.getWidth() / 2)
                for g in getattr(div, "geoms", [div]):
                    ax.plot(*g.xy, color="white", lw=0.8, ls=(0, (4, 4)), zorder=3)
    for e in normal:  # direction arrows and edge labels on lane 1 (inner side for labels: lane 0)
        for ln in e.getLanes():
            x, y, h = _point_at([p[:2] for p in ln.getShape()], 0.5)
            ax.annotate("", xy=(x + 0.15 * math.cos(h), y + 0.15 * math.sin(h)),
                        xytext=(x - 0.15 * math.cos(h), y - 0.15 * math.sin(h)),
                        arrowprops=dict(arrowstyle="-|>", color="black", lw=0.8), zorder=4)
        if name != "crossroad" or route_name is None:
            x, y, h = _point_at([p[:2] for p in e.getLanes()[1].getShape()], 0.5)
            ax.text(x - 0.75 * math.sin(h), y + 0.75 * math.cos(h), e.getID(), ha="center", va="center",
                    fontsize=9, color="#333333", zorder=5)
    for n in net.getNodes():
        x, y = n.getCoord()[:2]
        ax.plot(x, y, "k+", ms=6, zorder=5)
        ax.text(x + 0.15, y + 0.15, n.getID(), fontsize=9, fontweight="bold", zorder=5)
    title = f"{name} (lanes 0.5 m; lane 0 = rightmost, dark grey)"
    if route_name:
        route = nets.named_routes(name)[route_name]
        seen: dict[str, int] = {}
        for i, e in enumerate(route):
            nxt = route[(i + 1) % len(route)]
            ln = net.getLane(f"{e}_0")
            sh = [p[:2] for p in ln.getShape()]
            ax.plot(*zip(*sh), color=COL_ROUTE, lw=1.6, zorder=6)
            for c in ln.getOutgoing():
                if c.getToLane().getEdge().getID() == nxt and c.getToLane().getIndex() == 0:
                    via = c.getViaLaneID()
                    while via:
                        v = net.getLane(via)
                        ax.plot(*zip(*[p[:2] for p in v.getShape()]), color=COL_ROUTE, lw=1.6, ls=":", zorder=6)
                        nxt_conns = v.getOutgoing()
                        via = nxt_conns[0].getViaLaneID() if nxt_conns else ""
            k = seen.get(e, 0)
            seen[e] = k + 1
            frac = 0.5 if route.count(e) == 1 else (0.3, 0.7)[k % 2]
            x, y, h = _point_at(sh, frac)
            off = -0.55  # label outside lane 0, on its right-hand side
            ax.text(x - off * math.sin(h), y + off * math.cos(h), str(i + 1), ha="center", va="center",
                    fontsize=10, fontweight="bold", color="white", zorder=8,
                    bbox=dict(boxstyle="circle,pad=0.25", fc=COL_ROUTE, ec="none"))
        title += f"\nroute '{route_name}': segments 1..{len(route)} (red = lane 0, dotted = junction lanes)"
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.autoscale_view()
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    ax.set_xlim(x0 - 0.8, x1 + 0.8)
    ax.set_ylim(y0 - 0.8, y1 + 0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="built-in nets (default: all)")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "img")
    args = ap.parse_args(argv)
    for n in args.names or nets.builtin_names():
        print(draw(n, args.out, "test" if "test" in nets.named_routes(n) else None))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
