"""Collisions and off-road steps found from SUMO's own FCD output and the net, independently of the World.

The World counts collisions from its own state (and SUMO's reports); a soak wants a second opinion that shares
none of that code path. This module reads only what SUMO wrote (`fcd.xml`: every vehicle's front-bumper
position x, y [m] and angle [deg, clockwise from north] per step), the vehicles' sizes and the `.net.xml`:

- a footprint is the vehicle's length x width rectangle reaching back `length` from the front bumper along the
  FCD angle (SUMO's position is the front bumper by default);
- a collision is the start of an overlap (interiors intersect; touching edges do not count) of two footprints
  in consecutive steps, counted once per pair until they separate;
- a vehicle is off the road in a step when its footprint is not inside the drivable area: the union of every
  lane of the net (normal and junction-internal, each its centre line widened to its width) and every junction
  shape, grown by `tolerance` [m] (a chord of a curved lane cuts a corner of the outer lane by a few mm).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from tprl_sumo.geometry import box_corners_array, psi_from_sumo_angle

__all__ = ["FcdReport", "check_fcd", "drivable_area", "read_fcd", "DEFAULT_TOLERANCE_LANES"]

#: off-road tolerance in lane widths of the net's narrowest lane (0.5 m lanes: 1 cm; 3.5 m lanes: 7 cm)
DEFAULT_TOLERANCE_LANES = 0.02


@dataclass
class FcdReport:
    """What the FCD shows: collisions (rising edges), steps with an overlap, off-road steps per vehicle."""

    steps: int = 0  # timesteps in the file
    collisions: list[dict[str, Any]] = field(default_factory=list)  # {"time" [s], "a", "b", "overlap_m2"}
    overlap_steps: int = 0  # timesteps in which at least one pair overlaps
    offroad_steps: dict[str, int] = field(default_factory=dict)  # vehicle id -> steps with its footprint off road
    first_offroad: dict[str, float] = field(default_factory=dict)  # vehicle id -> first such time [s]
    tolerance: float = 0.0  # [m] the drivable area was grown by this

    @property
    def offroad_total(self) -> int:
        """Vehicle-steps off the road, summed over the vehicles."""
        return sum(self.offroad_steps.values())

    def as_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary."""
        return {"fcd_steps": self.steps, "fcd_collisions": len(self.collisions),
                "fcd_collision_events": self.collisions, "fcd_overlap_steps": self.overlap_steps,
                "offroad_steps": self.offroad_total, "offroad_by_vehicle": dict(self.offroad_steps),
                "first_offroad_s": dict(self.first_offroad), "offroad_tolerance_m": self.tolerance}


def read_fcd(path: str | Path) -> tuple[np.ndarray, list[str], np.ndarray]:
    """The FCD as (times [T] [s], vehicle ids [V], poses [T, V, 3] = front-bumper x, y [m] and SUMO angle [deg],
    NaN where a vehicle is absent)."""
    times: list[float] = []
    ids: dict[str, int] = {}
    rows: list[tuple[int, int, float, float, float]] = []
    for _, el in ET.iterparse(str(path), events=("end",)):
        if el.tag == "vehicle":
            vid = el.get("id", "")
            k = ids.setdefault(vid, len(ids))
            rows.append((len(times), k, float(el.get("x", "nan")), float(el.get("y", "nan")),
                         float(el.get("angle", "nan"))))
        elif el.tag == "timestep":
            times.append(float(el.get("time", "nan")))
            el.clear()
    poses = np.full((len(times), len(ids), 3), np.nan)
    if rows:
        arr = np.array(rows)
        poses[arr[:, 0].astype(int), arr[:, 1].astype(int)] = arr[:, 2:]
    return np.array(times), list(ids), poses


@lru_cache(maxsize=8)
def drivable_area(net_file: str) -> tuple[Any, float]:
    """(the net's drivable area as one shapely geometry, its narrowest lane width [m])."""
    import sumolib

    net = sumolib.net.readNet(net_file, withInternal=True)
    parts = []
    widths = []
    for e in net.getEdges():
        for ln in e.getLanes():
            shape = [p[:2] for p in ln.getShape()]
            if len(shape) >= 2:
                parts.append(shapely.LineString(shape).buffer(0.5 * ln.getWidth(), cap_style="flat"))
            if e.getFunction() != "internal":
                widths.append(ln.getWidth())
    for n in net.getNodes():
        shape = [p[:2] for p in n.getShape()]
        if len(shape) >= 3:
            parts.append(shapely.Polygon(shape).buffer(0))
    area = shapely.union_all(parts)
    return area, min(widths) if widths else 0.0


def _footprints(poses: np.ndarray, length: float, width: float) -> np.ndarray:
    """Corner arrays [T, 4, 2] of one vehicle's footprints from its FCD poses [T, 3] (front-bumper reference)."""
    psi = np.asarray(psi_from_sumo_angle(poses[:, 2]), dtype=float).reshape(-1)
    return box_corners_array(poses[:, 0], poses[:, 1], psi, length, width, back=length)


def check_fcd(fcd_file: str | Path, net_file: str | Path, sizes: Mapping[str, tuple[float, float]],
              tolerance: float | None = None) -> FcdReport:
    """Collisions and off-road steps in SUMO's FCD output.

    `sizes`: vehicle id -> (length, width) [m] (vehicles of the FCD without a size are an error: the footprint
    cannot be rebuilt). `tolerance` [m]: how far a footprint may reach past the drivable area (default
    `DEFAULT_TOLERANCE_LANES` narrowest lane widths).
    """
    times, ids, poses = read_fcd(fcd_file)
    missing = [v for v in ids if v not in sizes]
    if missing:
        raise ValueError(f"no (length, width) for FCD vehicles {missing}")
    area, lane_w = drivable_area(str(Path(net_file).resolve()))
    tol = DEFAULT_TOLERANCE_LANES * lane_w if tolerance is None else float(tolerance)
    grown = area.buffer(tol) if tol > 0 else area
    shapely.prepare(grown)
    report = FcdReport(steps=len(times), tolerance=tol)
    present = ~np.isnan(poses[:, :, 0])  # [T, V]
    boxes: list[np.ndarray] = []
    polys: list[np.ndarray] = []
    for k, vid in enumerate(ids):
        length, width = sizes[vid]
        corners = _footprints(poses[:, k], length, width)
        boxes.append(corners)
        pk = np.full(len(times), None, dtype=object)
        rows = np.flatnonzero(present[:, k])
        if rows.size:
            pk[rows] = shapely.polygons(corners[rows])
            off = rows[~shapely.within(pk[rows], grown)]
            if off.size:
                report.offroad_steps[vid] = int(off.size)
                report.first_offroad[vid] = float(times[off[0]])
        polys.append(pk)
    overlap_any = np.zeros(len(times), dtype=bool)
    for i in range(len(ids)):
        li, wi = sizes[ids[i]]
        for j in range(i + 1, len(ids)):
            lj, wj = sizes[ids[j]]
            both = present[:, i] & present[:, j]
            ci = boxes[i].mean(axis=1)
            cj = boxes[j].mean(axis=1)
            reach = 0.5 * (np.hypot(li, wi) + np.hypot(lj, wj))
            near = np.flatnonzero(both & (np.sum((ci - cj) ** 2, axis=1) <= reach * reach))
            hit = np.zeros(len(times), dtype=bool)
            if near.size:
                a, b = polys[i][near], polys[j][near]
                hit[near] = shapely.intersects(a, b) & ~shapely.touches(a, b)
            overlap_any |= hit
            starts = np.flatnonzero(hit & ~np.concatenate(([False], hit[:-1])))
            for t in starts:
                depth = float(shapely.area(shapely.intersection(polys[i][t], polys[j][t])))
                report.collisions.append({"time": float(times[t]), "a": ids[i], "b": ids[j],
                                          "overlap_m2": round(depth, 6)})
    report.collisions.sort(key=lambda c: (c["time"], c["a"], c["b"]))
    report.overlap_steps = int(overlap_any.sum())
    return report
