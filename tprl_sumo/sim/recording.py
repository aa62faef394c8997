"""Recording a run: per-step state of every vehicle (our table) beside SUMO's FCD output.

A recording directory holds `steps.csv` (one row per present vehicle per step), `fcd.xml` (SUMO's floating car
data, when the session wrote it), `scenario.toml` (a copy of the scenario file) and `meta.json`. Files are
written to temporary names and renamed, so an interrupted run never leaves a half-written table.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path
from typing import Any

from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.layout import RecordingDir
from tprl_sumo.sim.world import World

__all__ = ["Recorder", "STEP_COLUMNS", "read_steps", "prepare_record_dir"]

STEP_COLUMNS = ("step", "time", "id", "role", "x", "y", "psi", "speed", "accel", "lane_id", "s", "d", "lane",
                "laps", "progress", "overridden")


def prepare_record_dir(path: str | Path) -> Path:
    """Create an empty recording directory; refuse one that already holds files (never overwrite a run)."""
    from tprl_sumo.errors import UserError

    p = Path(path)
    if p.exists() and (not p.is_dir() or any(p.iterdir())):
        raise UserError(f"--record {p}: directory exists and is not empty; choose a new directory")
    p.mkdir(parents=True, exist_ok=True)
    return p


class Recorder:
    """Collects per-step vehicle rows from a `World` (attach with `world.listeners.append(recorder)`)."""

    def __init__(self, out_dir: str | Path) -> None:
        self.out_dir = Path(out_dir)
        self.rows: list[tuple] = []

    def __call__(self, world: World) -> None:
        step = world.session.step_count
        t = round(world.time, 6)
        for st in world.states.values():
            if st.present:
                self.rows.append((step, t, st.id, st.role, round(st.x, 5), round(st.y, 5), round(st.psi, 6),
                                  round(st.speed, 5), round(st.accel, 5), st.lane_id, round(st.s, 5),
                                  round(st.d, 5), st.lane, st.laps, round(st.progress, 5), int(st.overridden)))

    def write(self, world: World, extra_meta: dict[str, Any] | None = None) -> None:
        """Write steps.csv, scenario.toml and meta.json atomically (the fields: docs/cli.md)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        files = RecordingDir(self.out_dir)
        tmp = files.steps.with_name(files.steps.name + ".tmp")
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(STEP_COLUMNS)
            w.writerows(self.rows)
        os.replace(tmp, files.steps)
        sc = world.scenario
        if sc.path is not None:
            shutil.copyfile(sc.path, files.scenario)
        meta = {
            "scenario": sc.name,
            "scenario_path": str(sc.path) if sc.path else None,
            "net_file": str(sc.net_file),
            "seed": world.session.seed,
            "step_length": sc.step_length,
            "sim_steps": world.session.step_count,
            "sim_time": world.time,
            "vehicles": {v.id: {"role": v.role, "length": v.length, "width": v.width} for v in sc.vehicles},
            "collisions": [vars(c) for c in world.collisions],
            "sumo_unconfirmed_collisions": [vars(c) for c in world.unconfirmed],
            # per ego: steps SUMO had it off its network / on another lane than ours (SUMO's car following and
            # collision check then miss it; expected 0, our own state and footprint test do not depend on it)
            "sumo_offnet_steps": {st.id: st.sumo_offnet_steps for st in world.egos},
            "sumo_wrong_lane_steps": {st.id: st.sumo_wrong_lane_steps for st in world.egos},
            **(extra_meta or {}),
        }
        atomic_write_text(files.meta, json.dumps(meta, indent=2))


def read_steps(path: str | Path) -> list[dict[str, str]]:
    """Rows of a recording's steps.csv as dicts (strings; callers convert what they need)."""
    with Path(path).open(newline="") as fh:
        return list(csv.DictReader(fh))
