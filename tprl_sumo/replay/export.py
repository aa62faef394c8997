"""Export a recorded run as a self-contained replay bundle (sumo-gui, `play.py`, video).

Lookup of the recording in RUN_DIR (first match wins):

1. RUN_DIR itself holds `steps.csv` and `meta.json` (`tprl scenario run --record DIR`, a training episode dir);
2. RUN_DIR/recording/ does (an evaluation dir of `tprl evaluate`);
3. RUN_DIR/episodes/epoch_<K>/ (or its recording/ subdir) does (a training run): `--episode K` picks epoch K;
   without it the highest K is taken.

The optional side files `trace.csv`, `events.json`, `plans.json`, `metrics.json` are looked up beside the
recording first, then one level above it (the evaluation layout EVAL_DIR/{trace.csv, recording/}); a trace
whose steps and times do not match the recording is an error, not silently used.

The bundle (written to a temporary sibling directory, then renamed: bad input never leaves a half bundle):
`bundle.json` (manifest), `net.net.xml`, `replay.sumocfg`, `view.xml`, `steps.csv` (the recorded poses: the
truth play.py replays), `fcd.xml` (SUMO's FCD of every vehicle; generated from steps.csv if the recording has
none), `timeline.json` (ego status change points + events), `plans.json` (if recorded), the copied
`meta.json`, `scenario.toml`, `trace.csv`, `events.json`, `metrics.json` (when present), `README.md`, `play.py`.
"""

from __future__ import annotations

import bisect
import csv
import json
import os
import shutil
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

from tprl_sumo.errors import UserError
from tprl_sumo.geometry import front_bumper, sumo_angle
from tprl_sumo.layout import EPISODE_SIDE_FILES, RecordingDir, RunDir
from tprl_sumo.replay import bundle_play as bp

__all__ = ["RecordingError", "Source", "locate", "export_bundle", "build_timeline", "BRAKE_FLASH_S"]

#: without a trace, an emergency brake known only from events.json shows as warning for this long [s]
BRAKE_FLASH_S = 1.0
COMMAND_NAMES = {"0": "stay", "1": "left", "2": "right"}
SIDE_FILES = EPISODE_SIDE_FILES


class RecordingError(UserError):
    """A recording (or a side file) is missing or corrupt; the message names the file."""


# --------------------------------------------------------------------------------------------- lookup
@dataclass
class Source:
    """Where the pieces of one recorded run are."""

    recording: Path
    label: str
    side: dict[str, Path] = field(default_factory=dict)  # file name -> path, for the SIDE_FILES found

    def get(self, name: str) -> Path | None:
        return self.side.get(name)


def _is_recording(d: Path) -> bool:
    return RecordingDir(d).exists()


def _episodes(run_dir: Path) -> dict[int, Path]:
    run = RunDir(run_dir)
    return {k: run.episode(k).root for k in run.recorded_epochs()}


def locate(run_dir: str | Path, episode: int | None = None) -> Source:
    """Find the recording and its side files in RUN_DIR (see the module docstring); RecordingError if none."""
    root = Path(run_dir)
    if not root.exists():
        raise RecordingError(f"{root}: no such directory")
    if not root.is_dir():
        raise RecordingError(f"{root}: not a directory (expected a recording, evaluation or training run dir)")
    episodes = _episodes(root)
    if episode is not None:
        if not episodes:
            raise RecordingError(f"--episode {episode}: {root / 'episodes'} has no epoch_<K> directories "
                                 "(--episode is for training runs)")
        if episode not in episodes:
            raise RecordingError(f"--episode {episode}: no {root / 'episodes' / f'epoch_{episode}'} "
                                 f"(recorded epochs: {', '.join(map(str, sorted(episodes)))})")
        base, label = episodes[episode], f"episode {episode} of {root}"
    elif _is_recording(root) or (root / "recording").is_dir():
        base, label = root, str(root)
    elif episodes:
        k = max(episodes)
        base, label = episodes[k], f"episode {k} (latest of {len(episodes)}) of {root}"
    else:
        base, label = root, str(root)
    rec = base if _is_recording(base) or not (base / "recording").is_dir() else base / "recording"
    for name in (RecordingDir(rec).steps.name, RecordingDir(rec).meta.name):
        if not (rec / name).is_file():
            where = f"{rec}" if rec == root else f"{rec} (looked up from {root})"
            raise RecordingError(f"{rec / name}: missing; {where} is not a recording (expected steps.csv and "
                                 "meta.json, as written by `tprl scenario run --record DIR` or `tprl evaluate`)")
    side: dict[str, Path] = {}
    for name in SIDE_FILES:
        for d in (rec, rec.parent):
            if (d / name).is_file():
                side[name] = d / name
                break
    return Source(rec, label, side)


# -------------------------------------------------------------------------------------------- reading
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({exc})") from None


def _load_meta(path: Path) -> dict[str, Any]:
    meta = _read_json(path)
    if not isinstance(meta, dict):
        raise RecordingError(f"{path}: expected a JSON object")
    for key in ("step_length", "vehicles", "net_file"):
        if key not in meta:
            raise RecordingError(f"{path}: missing key {key!r}")
    try:
        dt = float(meta["step_length"])
    except (TypeError, ValueError):
        raise RecordingError(f"{path}: step_length must be a number (got {meta['step_length']!r})") from None
    if not dt > 0:
        raise RecordingError(f"{path}: step_length must be > 0 (got {dt})")
    veh = meta["vehicles"]
    if not isinstance(veh, dict) or not veh:
        raise RecordingError(f"{path}: vehicles must be a non-empty object {{id: {{role, length, width}}}}")
    for vid, spec in veh.items():
        try:
            length, width = float(spec["length"]), float(spec["width"])
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"{path}: vehicles.{vid}: needs numeric length and width (got {spec!r})") from None
        if not (length > 0 and width > 0):
            raise RecordingError(f"{path}: vehicles.{vid}: length and width must be > 0 (got {spec!r})")
    return meta


def _check_fcd(path: Path) -> int:
    """Number of <timestep> elements of a well-formed FCD file; RecordingError when it is corrupt."""
    n = 0
    try:
        for _, el in ET.iterparse(path, events=("end",)):
            if el.tag == "timestep":
                n += 1
                el.clear()
    except ET.ParseError as exc:
        raise RecordingError(f"{path}: corrupt FCD XML ({exc})") from None
    return n


def _flag(v: str | None) -> bool:
    return v is not None and v.strip() not in ("", "0", "false", "False")


@dataclass
class TraceRow:
    step: int
    time: float
    command: str  # '' | '0' | '1' | '2'
    accepted: str  # '' | '1' | '0'
    refusal: str
    executing: bool | None  # None: column absent
    brake: bool
    violated: tuple[str, ...]


def _read_trace(path: Path, egos: set[str], step_time: dict[int, float], dt: float
                ) -> tuple[dict[str, list[TraceRow]], list[str]]:
    """trace.csv -> (rows per ego sorted by step, rule names); checks that it belongs to this recording."""
    try:
        fh = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from None
    with fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        for need in ("step", "time", "ego"):
            if need not in cols:
                raise RecordingError(f"{path}: missing column {need!r} (header: {', '.join(cols) or 'empty'})")
        rules = [c[len("violated_"):] for c in cols if c.startswith("violated_")]
        has_exec = "executing" in cols
        out: dict[str, list[TraceRow]] = {}
        checked = 0
        for lineno, r in enumerate(reader, start=2):
            try:
                step, t = int(r["step"]), float(r["time"])
            except (TypeError, ValueError):
                raise RecordingError(f"{path}:{lineno}: step and time must be numbers "
                                     f"(got {r.get('step')!r}, {r.get('time')!r})") from None
            ego = r["ego"]
            if ego not in egos:
                raise RecordingError(f"{path}:{lineno}: ego {ego!r} is not an ego of this recording "
                                     f"({', '.join(sorted(egos))}); the trace belongs to another run")
            if checked < 3 or lineno % 997 == 0:
                rec_t = step_time.get(step)
                if rec_t is None or abs(rec_t - t) > 0.5 * dt:
                    raise RecordingError(f"{path}:{lineno}: step {step} at t = {t:g} s is not in the recording "
                                         f"(there {'missing' if rec_t is None else f't = {rec_t:g} s'}); the "
                                         "trace belongs to another run")
                checked += 1
            cmd = (r.get("command") or "").strip()
            if cmd not in ("", "0", "1", "2"):
                raise RecordingError(f"{path}:{lineno}: command must be 0, 1, 2 or empty (got {cmd!r})")
            out.setdefault(ego, []).append(TraceRow(
                step, t, cmd, (r.get("accepted") or "").strip(), (r.get("refusal") or "").strip(),
                _flag(r.get("executing")) if has_exec else None, _flag(r.get("emergency_brake")),
                tuple(rule for rule in rules if _flag(r.get(f"violated_{rule}")))))
    for rows in out.values():
        rows.sort(key=lambda row: row.step)
    return out, rules


def _read_events(path: Path, egos: set[str]) -> dict[str, list[dict[str, Any]]]:
    raw = _read_json(path)
    if not isinstance(raw, dict):
        raise RecordingError(f"{path}: expected an object with violations, commands, emergency_brakes")
    out: dict[str, list[dict[str, Any]]] = {}
    for key in ("violations", "commands", "emergency_brakes"):
        items = raw.get(key, [])
        if not isinstance(items, list):
            raise RecordingError(f"{path}: {key} must be a list (got {type(items).__name__})")
        for k, ev in enumerate(items):
            if not isinstance(ev, dict) or "time" not in ev or "ego" not in ev:
                raise RecordingError(f"{path}: {key}[{k}]: needs time and ego (got {ev!r})")
            try:
                float(ev["time"])
            except (TypeError, ValueError):
                raise RecordingError(f"{path}: {key}[{k}].time: not a number ({ev['time']!r})") from None
            if ev["ego"] not in egos:
                raise RecordingError(f"{path}: {key}[{k}]: ego {ev['ego']!r} is not an ego of this recording")
        out[key] = items
    return out


def _read_plans(path: Path, egos: set[str]) -> list[dict[str, Any]]:
    raw = _read_json(path)
    if not isinstance(raw, list):
        raise RecordingError(f"{path}: expected a list of plans {{ego, time, t, x, y}}")
    plans = []
    for k, p in enumerate(raw):
        try:
            ego, t0 = p["ego"], float(p["time"])
            t, x, y = ([float(v) for v in p[c]] for c in ("t", "x", "y"))
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{path}: plan {k}: needs ego, time and numeric lists t, x, y ({exc})") from None
        if ego not in egos:
            raise RecordingError(f"{path}: plan {k}: ego {ego!r} is not an ego of this recording")
        if not (len(t) == len(x) == len(y)):
            raise RecordingError(f"{path}: plan {k}: t, x, y differ in length ({len(t)}, {len(x)}, {len(y)})")
        plans.append({"ego": ego, "time": t0, "t": [round(v, 4) for v in t], "x": [round(v, 5) for v in x],
                      "y": [round(v, 5) for v in y]})
    return plans


# ------------------------------------------------------------------------------------------- timeline
def _runs(rows: list[TraceRow], pred) -> Iterable[tuple[TraceRow, TraceRow, int]]:
    """Maximal runs of consecutive rows where pred holds: (first, last, count)."""
    first = last = None
    n = 0
    for row in rows:
        if pred(row):
            if first is None:
                first, n = row, 0
            last, n = row, n + 1
        elif first is not None:
            yield first, last, n
            first = None
    if first is not None:
        yield first, last, n


def _status_from_trace(rows: list[TraceRow]) -> list[tuple[int, float, bp.Status]]:
    """Per-step status: the lane-change colour while an accepted change executes, plus rules and brake."""
    out: list[tuple[int, float, bp.Status]] = []
    direction: str | None = None  # side of the last accepted lane-change command
    for row in rows:
        if row.command:
            if row.command in ("1", "2") and _flag(row.accepted):
                direction = COMMAND_NAMES[row.command]
            elif row.executing is None:
                direction = None  # no executing column: a change shows until the next decision
        if row.executing is None:
            cmd = direction or "stay"
        else:
            cmd = direction if row.executing and direction else "stay"
        out.append((row.step, row.time, bp.Status(cmd, row.violated, row.brake)))
    return out


def _status_from_events(events: dict[str, list[dict[str, Any]]], ego: str, steps: list[int], times: list[float],
                        dt: float) -> list[tuple[int, float, bp.Status]]:
    """Status without a trace: violations at their steps, lane changes from accepted to completed, brakes flashed."""
    def step_of(ev: dict[str, Any]) -> int:
        if "step" in ev:
            return int(ev["step"])
        t = float(ev["time"])
        i = min(bisect.bisect_left(times, t), len(times) - 1)
        if i > 0 and t - times[i - 1] < times[i] - t:
            i -= 1
        return steps[i]

    viol: dict[int, set[str]] = {}
    for ev in events.get("violations", []):
        if ev["ego"] == ego:
            viol.setdefault(step_of(ev), set()).add(str(ev.get("rule", "?")))
    change: list[tuple[int, str | None]] = []  # (step, direction or None at the end of a change)
    for ev in events.get("commands", []):
        if ev["ego"] != ego:
            continue
        kind, detail = str(ev.get("kind", "")), str(ev.get("detail", ""))
        if kind == "command_accepted" and detail in ("left", "right"):
            change.append((step_of(ev), detail))
        elif kind == "lane_change_completed":
            change.append((step_of(ev), None))
    flash = max(1, round(BRAKE_FLASH_S / dt))
    brake: set[int] = set()
    for ev in events.get("emergency_brakes", []):
        if ev["ego"] == ego:
            s0 = step_of(ev)
            brake.update(range(s0, s0 + flash))
    change.sort(key=lambda c: c[0])
    out = []
    ci, direction = 0, None
    for step, t in zip(steps, times):
        while ci < len(change) and change[ci][0] <= step:
            direction = change[ci][1]
            ci += 1
        out.append((step, t, bp.Status(direction or "stay", tuple(sorted(viol.get(step, ()))), step in brake)))
    return out


def _change_points(seq: list[tuple[int, float, bp.Status]]) -> list[dict[str, Any]]:
    pts: list[dict[str, Any]] = []
    prev: bp.Status | None = None
    for step, t, st in seq:
        if st != prev:
            pts.append({"step": step, "time": round(t, 6), "command": st.command, "violated": list(st.violated),
                        "emergency_brake": st.emergency_brake})
            prev = st
    return pts


def build_timeline(
    egos: list[str],
    steps: list[int],
    times: list[float],
    dt: float,
    trace: dict[str, list[TraceRow]] | None,
    rules: list[str],
    events: dict[str, list[dict[str, Any]]] | None,
    collisions: list[dict[str, Any]],
) -> dict[str, Any]:
    """timeline.json: per-ego status change points and a time-sorted event list (see docs/replay.md)."""
    status: dict[str, list[dict[str, Any]]] = {}
    evs: list[dict[str, Any]] = []
    ev_in = events or {}
    brake_reasons = {(e["ego"], round(float(e["time"]), 6)): e.get("reason", "") for e in
                     ev_in.get("emergency_brakes", [])}
    for ego in egos:
        rows = (trace or {}).get(ego)
        if rows:
            seq = _status_from_trace(rows)
            for rule in rules:
                for a, b, n in _runs(rows, lambda r, rule=rule: rule in r.violated):
                    evs.append({"time": a.time, "end": b.time, "ego": ego, "kind": "violation", "rule": rule,
                                "steps": n})
            for a, b, n in _runs(rows, lambda r: r.brake):
                reason = brake_reasons.get((ego, round(a.time, 6)))
                if reason is None:  # the brake's event may carry the time of the step it was decided in
                    reason = next((v for (e, t), v in brake_reasons.items() if e == ego and abs(t - a.time) <= 2 * dt),
                                  "")
                evs.append({"time": a.time, "end": b.time, "ego": ego, "kind": "emergency_brake",
                            "detail": reason, "steps": n})
            if not ev_in.get("commands"):
                last: dict[str, Any] | None = None
                for row in rows:
                    if row.command not in ("1", "2"):
                        continue
                    acc = _flag(row.accepted)
                    key = (row.command, acc, row.refusal)
                    if last is not None and last["_key"] == key:
                        last["count"] += 1
                        last["end"] = row.time
                        continue
                    last = {"time": row.time, "ego": ego, "kind": "command", "command": COMMAND_NAMES[row.command],
                            "accepted": acc, "detail": "" if acc else row.refusal, "count": 1, "_key": key}
                    evs.append(last)
        elif events:
            seq = _status_from_events(events, ego, steps, times, dt)
            viol_rows = [TraceRow(s, t, "", "", "", None, st.emergency_brake, st.violated) for s, t, st in seq]
            for rule in sorted({r for _, _, st in seq for r in st.violated}):
                for a, b, n in _runs(viol_rows, lambda r, rule=rule: rule in r.violated):
                    evs.append({"time": a.time, "end": b.time, "ego": ego, "kind": "violation", "rule": rule,
                                "steps": n})
            for e in events.get("emergency_brakes", []):
                if e["ego"] == ego:
                    evs.append({"time": float(e["time"]), "ego": ego, "kind": "emergency_brake",
                                "detail": e.get("reason", "")})
        else:
            continue
        status[ego] = _change_points(seq)
    # the side of a refused command is in the trace (events.json only gives the reason)
    side_at = {(ego, round(r.time, 6)): COMMAND_NAMES[r.command] for ego, rows in (trace or {}).items()
               for r in rows if r.command in ("1", "2")}
    for e in ev_in.get("commands", []):
        kind, detail = str(e.get("kind", "")), e.get("detail", "")
        t = float(e["time"])
        if kind in ("command_accepted", "command_refused"):
            side = detail if kind == "command_accepted" else \
                e.get("command") or side_at.get((e["ego"], round(t, 6)), "lane change")
            evs.append({"time": t, "ego": e["ego"], "kind": "command", "accepted": kind == "command_accepted",
                        "command": side, "detail": "" if kind == "command_accepted" else detail})
        else:
            evs.append({"time": t, "ego": e["ego"], "kind": kind or "event", "detail": detail})
    for c in collisions:
        try:
            evs.append({"time": float(c["time"]), "kind": "collision", "a": c.get("a"), "b": c.get("b"),
                        "source": c.get("source", "")})
        except (KeyError, TypeError, ValueError):
            continue
    for e in evs:
        e.pop("_key", None)
        e["time"] = round(float(e["time"]), 6)
        if "end" in e:
            e["end"] = round(float(e["end"]), 6)
    evs.sort(key=lambda e: (e["time"], str(e.get("ego", "")), e["kind"]))
    return {"rules": rules, "egos": egos, "status": status, "events": evs}


# ------------------------------------------------------------------------------------------- writing
def _net_boundary(net: Path) -> tuple[float, float, float, float]:
    """convBoundary of a SUMO net (read from its <location> element, without loading the net)."""
    try:
        for _, el in ET.iterparse(net, events=("start",)):
            if el.tag == "location":
                xmin, ymin, xmax, ymax = (float(v) for v in el.get("convBoundary", "").split(","))
                return xmin, ymin, xmax, ymax
    except (ET.ParseError, ValueError) as exc:
        raise RecordingError(f"{net}: not a readable SUMO net ({exc})") from None
    raise RecordingError(f"{net}: no <location convBoundary=...> (not a SUMO net?)")


def view_xml(boundary: tuple[float, float, float, float], step_length: float) -> str:
    """sumo-gui settings: a model-scale scheme (grey lanes and junctions, no borders, link decals, rules or
    direction arrows, which render as artefacts at 0.5 m lanes), the viewport on the map, real-time delay."""
    xmin, ymin, xmax, ymax = boundary
    grey = "90,90,90"
    return f"""<viewsettings>
    <scheme name="tprl model scale">
        <background backgroundColor="white" showGrid="0"/>
        <edges laneEdgeMode="0" laneShowBorders="0" showLinkDecals="0" showLinkRules="0" showDirection="0"
               showRails="0" showSublanes="0" spreadSuperposed="0">
            <colorScheme name="uniform">
                <entry color="{grey}" name="road"/>
                <entry color="grey" name="sidewalk"/>
                <entry color="192,66,44" name="bike lane"/>
                <entry color="0,0,0,0" name="green verge"/>
                <entry color="150,200,200" name="waterway"/>
                <entry color="0,0,0,0" name="railway"/>
                <entry color="200,240,240" name="rails on road"/>
                <entry color="{grey}" name="no passenger"/>
                <entry color="255,0,0" name="closed"/>
                <entry color="0,255,0" name="connector"/>
                <entry color="255,0,255" name="forbidden"/>
            </colorScheme>
        </edges>
        <vehicles vehicleMode="0" vehicleQuality="2" vehicle_minSize="1" vehicle_exaggeration="1"
                  showBlinker="0" vehicleName_show="0"/>
        <junctions junctionMode="0" drawShape="1" drawLinkTLIndex="0" drawLinkJunctionIndex="0"
                   drawCrossingsAndWalkingareas="0">
            <colorScheme name="uniform">
                <entry color="{grey}"/>
                <entry color="150,200,200" name="waterway"/>
                <entry color="0,0,0,0" name="railway"/>
            </colorScheme>
        </junctions>
    </scheme>
    <!-- zoom 100 = the whole net; play.py sets the exact boundary through TraCI -->
    <viewport zoom="100" x="{0.5 * (xmin + xmax):.4f}" y="{0.5 * (ymin + ymax):.4f}"/>
    <!-- sumo-gui delay is in ms per simulated second: 1000 = real time (step length {step_length:g} s) -->
    <delay value="1000"/>
</viewsettings>
"""


def sumocfg_xml(begin: float, end: float, step_length: float) -> str:
    """A sumo-gui config on the bundle's net with no vehicles of its own (play.py adds them through TraCI)."""
    return f"""<configuration>
    <input>
        <net-file value="net.net.xml"/>
    </input>
    <time>
        <begin value="{begin:.6f}"/>
        <end value="{end:.6f}"/>
        <step-length value="{step_length!r}"/>
    </time>
    <processing>
        <collision.action value="none"/>
        <time-to-teleport value="-1"/>
        <ignore-route-errors value="true"/>
    </processing>
    <report>
        <no-step-log value="true"/>
        <no-warnings value="true"/>
        <duration-log.disable value="true"/>
    </report>
    <gui_only>
        <gui-settings-file value="view.xml"/>
    </gui_only>
</configuration>
"""


def _write_fcd(path: Path, bundle_steps: list[int], times: list[float], frames: list[dict[str, bp.CentrePose]],
               vehicles: dict[str, dict[str, Any]], dt: float) -> None:
    """SUMO-style FCD from steps.csv (front-bumper x, y; SUMO angle; times one step earlier, like SUMO's)."""
    with path.open("w", encoding="utf-8") as fh:
        fh.write('<?xml version="1.0" encoding="UTF-8"?>\n<!-- generated by tprl replay export from steps.csv -->\n')
        fh.write("<fcd-export>\n")
        for t, frame in zip(times, frames):
            fh.write(f'    <timestep time="{t - dt:.3f}">\n')
            for vid, p in frame.items():
                fx, fy = front_bumper(p.x, p.y, p.psi, float(vehicles[vid]["length"]))
                fh.write(f'        <vehicle id={quoteattr(vid)} x="{fx:.4f}" y="{fy:.4f}" '
                         f'angle="{sumo_angle(p.psi):.4f}" type={quoteattr("vt_" + vid)} speed="{p.speed:.4f}"/>\n')
            fh.write("    </timestep>\n")
        fh.write("</fcd-export>\n")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("tprl-sumo")
    except Exception:  # not installed as a distribution
        return "unknown"


def _readme(manifest: dict[str, Any], timeline: dict[str, Any], n_events_shown: int = 40) -> str:
    m = manifest
    veh = ", ".join(f"{v} ({d['role']}, {d['length']:g} x {d['width']:g} m)" for v, d in m["vehicles"].items())
    evs = timeline["events"]
    lines = [
        f"# Replay: {m.get('scenario') or 'recorded run'}",
        "",
        f"Recorded run of scenario `{m.get('scenario')}` (seed {m.get('seed')}): t = {m['begin']:g} .. {m['end']:g} s, "
        f"{m['n_steps']} steps of {m['step_length']:g} s. Vehicles: {veh}. Exported "
        f"{m['exported_at']} from `{m['source']}` by tprl-sumo {m['exported_by']}.",
        "",
        "## Watch",
        "",
        "```",
        "python play.py                              # sumo-gui, real time; needs only: pip install eclipse-sumo traci",
        "python play.py --speed 4 --begin 60         # 4x from t = 60 s (--end T, --track VEHICLE, --keep-open)",
        "xvfb-run -a python play.py --screenshot shot.png --at 30   # a screenshot at t = 30 s, no display needed",
        "tprl replay play .                          # the same through tprl-sumo",
        "tprl replay video . --out run.mp4           # top-down matplotlib video (no display needed)",
        "```",
        "",
        "SUMO's own FCD replayer (vehicles as points) also works: "
        "`SUMO_HOME=$(python -c 'import sumo; print(sumo.SUMO_HOME)') python $SUMO_HOME/tools/fcdReplay.py "
        "-k replay.sumocfg -f fcd.xml`.",
        "",
        "## Colours",
        "",
        "Ego: orange = staying in lane (its own colour), green = changing to the left, purple = changing to the right, "
        "red = a rule is violated or the emergency brake is active. Other vehicles: blue. "
        + ("The black polyline is the accepted plan (rear axle)." if m["files"].get("plans") else ""),
        "",
        "## Files",
        "",
        "- `play.py`: the player (traci + sumo-gui); every vehicle is placed with `moveToXY(keepRoute=2)` at its "
        "pose from `steps.csv` each step, so the replay equals the recording.",
        "- `steps.csv`: recorded poses, one row per vehicle per step (x, y = vehicle centre [m], "
        "psi [rad, CCW from +x]).",
        "- `fcd.xml`: SUMO floating car data of every vehicle (SUMO convention: x, y = front bumper; timestep times "
        "are one step earlier than steps.csv's time column).",
        "- `net.net.xml`, `replay.sumocfg`, `view.xml`: the map, a sumo-gui config, the model-scale view settings.",
        "- `timeline.json`: ego status change points (command, violated rules, emergency brake) and events.",
        "- `bundle.json`: manifest (vehicles, sizes, colours, times, files)."
        + (" `trace.csv`: the evaluation's per-step trace." if m["files"].get("trace") else "")
        + (" `events.json`: the run's events." if m["files"].get("events") else "")
        + (" `plans.json`: accepted plans." if m["files"].get("plans") else "")
        + (" `metrics.json`: the evaluation's metrics." if m["files"].get("metrics") else ""),
        "",
        "## Timeline",
        "",
    ]
    counts: dict[str, int] = {}
    for e in evs:
        counts[e["kind"]] = counts.get(e["kind"], 0) + 1
    if not evs:
        lines.append("No events recorded" + ("" if m.get("has_timeline_source") else
                                             " (the recording has no trace.csv or events.json)") + ".")
    else:
        lines.append(", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + ".")
        lines += ["", "```"] + [bp.describe_event(e) for e in evs[:n_events_shown]]
        if len(evs) > n_events_shown:
            lines.append(f"... {len(evs) - n_events_shown} more in timeline.json")
        lines.append("```")
    return "\n".join(lines) + "\n"


def export_bundle(
    run_dir: str | Path,
    out: str | Path,
    *,
    episode: int | None = None,
    net: str | Path | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Write the replay bundle of RUN_DIR's recording to OUT; returns a summary (path, files, sizes, seconds).

    `net` overrides the net file named in meta.json (for recordings moved to another machine). `force`
    replaces an existing OUT. Every input is read and checked before anything is written to OUT.
    """
    t_start = time.perf_counter()
    out = Path(out)
    if out.exists() and not force:
        raise UserError(f"--out {out}: already exists; choose a new directory or pass --force to replace it")
    src = locate(run_dir, episode)
    rec = src.recording
    files_in = RecordingDir(rec)
    meta = _load_meta(files_in.meta)
    vehicles = {vid: {"role": str(spec.get("role", "target")), "length": float(spec["length"]),
                      "width": float(spec["width"])} for vid, spec in meta["vehicles"].items()}
    dt = float(meta["step_length"])
    net_file = Path(net) if net is not None else Path(str(meta["net_file"]))
    if not net_file.is_absolute() and net is None:
        net_file = (rec / net_file) if (rec / net_file).exists() else net_file
    if not net_file.is_file():
        hint = "" if net is not None else f" (named by {rec / 'meta.json'}; pass --net FILE if the net moved)"
        raise RecordingError(f"{net_file}: net file missing{hint}")
    try:
        steps, times, frames = bp._read_steps(files_in.steps, set(vehicles))
    except bp.BundleError as exc:
        raise RecordingError(str(exc).replace("is not in bundle.json", "is not in meta.json")) from None
    step_time = dict(zip(steps, times))
    egos = [v for v, d in vehicles.items() if d["role"] == "ego"]
    fcd_src = files_in.fcd
    n_fcd = _check_fcd(fcd_src) if fcd_src.exists() else None
    trace = rules = None
    if src.get("trace.csv"):
        trace, rules = _read_trace(src.side["trace.csv"], set(egos), step_time, dt)
    events = _read_events(src.side["events.json"], set(egos)) if src.get("events.json") else None
    plans = _read_plans(src.side["plans.json"], set(egos)) if src.get("plans.json") else None
    if src.get("metrics.json"):
        _read_json(src.side["metrics.json"])  # checked here, copied as it is
    if rules is None:
        rules = sorted({str(v.get("rule")) for v in (events or {}).get("violations", [])})
    timeline = build_timeline(egos, steps, times, dt, trace, rules, events, list(meta.get("collisions") or []))

    # viewport: the net's boundary, grown to every recorded position
    xmin, ymin, xmax, ymax = _net_boundary(net_file)
    for frame in frames:
        for p in frame.values():
            xmin, ymin, xmax, ymax = min(xmin, p.x), min(ymin, p.y), max(xmax, p.x), max(ymax, p.y)
    boundary = (round(xmin, 4), round(ymin, 4), round(xmax, 4), round(ymax, 4))
    for d in vehicles.values():
        d["color"] = list(bp.COLORS["stay"] if d["role"] == "ego" else bp.COLORS["target"])

    files = {"net": "net.net.xml", "steps": "steps.csv", "fcd": "fcd.xml", "sumocfg": "replay.sumocfg",
             "view": "view.xml", "timeline": "timeline.json", "meta": "meta.json", "readme": "README.md",
             "player": "play.py"}
    copies = {"trace": "trace.csv", "events": "events.json", "metrics": "metrics.json"}
    for key, name in copies.items():
        if src.get(name):
            files[key] = name
    if plans is not None:
        files["plans"] = "plans.json"
    if files_in.scenario.is_file():
        files["scenario"] = "scenario.toml"
    manifest = {
        "format": bp.BUNDLE_FORMAT,
        "version": bp.BUNDLE_VERSION,
        "scenario": meta.get("scenario"),
        "seed": meta.get("seed"),
        "step_length": dt,
        "begin": times[0],
        "end": times[-1],
        "first_step": steps[0],
        "last_step": steps[-1],
        "n_steps": len(steps),
        "net": files["net"],
        "net_source": str(net_file),
        "boundary": list(boundary),
        "vehicles": vehicles,
        "egos": egos,
        "rules": rules,
        "colors": {k: list(v) for k, v in bp.COLORS.items()},
        "files": files,
        "fcd_source": "recording" if n_fcd is not None else "generated from steps.csv",
        "has_timeline_source": bool(trace or events),
        "source": str(src.recording.resolve()),
        "source_label": src.label,
        "exported_by": _version(),
        "exported_at": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }

    # write everything into a temporary sibling, then rename it into place
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        shutil.copyfile(net_file, tmp / files["net"])
        shutil.copyfile(files_in.steps, tmp / files["steps"])
        if n_fcd is not None:
            shutil.copyfile(fcd_src, tmp / files["fcd"])
        else:
            _write_fcd(tmp / files["fcd"], steps, times, frames, vehicles, dt)
        (tmp / files["sumocfg"]).write_text(sumocfg_xml(times[0] - dt, times[-1], dt), encoding="utf-8")
        (tmp / files["view"]).write_text(view_xml(boundary, dt), encoding="utf-8")
        (tmp / files["timeline"]).write_text(json.dumps(timeline, indent=1), encoding="utf-8")
        shutil.copyfile(files_in.meta, tmp / files["meta"])
        for key, name in copies.items():
            if key in files:
                shutil.copyfile(src.side[name], tmp / name)
        if plans is not None:
            (tmp / files["plans"]).write_text(json.dumps(plans), encoding="utf-8")
        if "scenario" in files:
            shutil.copyfile(files_in.scenario, tmp / files["scenario"])
        player = tmp / files["player"]
        shutil.copyfile(Path(bp.__file__), player)
        player.chmod(0o755)
        (tmp / files["readme"]).write_text(_readme(manifest, timeline), encoding="utf-8")
        (tmp / "bundle.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private
        if out.exists():  # --force: swap the old bundle out only now that the new one is complete
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            if old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink()
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    sizes = {name: (out / name).stat().st_size for name in sorted(os.listdir(out))}
    return {
        "bundle": str(out),
        "source": src.label,
        "scenario": meta.get("scenario"),
        "steps": len(steps),
        "time_s": [times[0], times[-1]],
        "vehicles": list(vehicles),
        "events": len(timeline["events"]),
        "timeline_from": "trace.csv" if trace else ("events.json" if events else None),
        "fcd": manifest["fcd_source"],
        "files": sizes,
        "bytes": sum(sizes.values()),
        "seconds": round(time.perf_counter() - t_start, 3),
    }

