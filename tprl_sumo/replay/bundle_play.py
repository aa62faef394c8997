#!/usr/bin/env python3
"""Replay a tprl-sumo replay bundle in sumo-gui: every vehicle moves exactly as recorded.

This file is copied into every bundle as `play.py` and needs only the eclipse-sumo wheel (`pip install
eclipse-sumo traci`): it never imports tprl_sumo. Usage:

    python BUNDLE/play.py                              # watch (real time; the GUI's delay slider changes it)
    python BUNDLE/play.py --speed 4 --begin 120        # 4x, starting at t = 120 s
    python BUNDLE/play.py --screenshot shot.png --at 42.5   # write a screenshot at t = 42.5 s and exit
    xvfb-run -a python BUNDLE/play.py --screenshot shot.png --at 42.5   # the same without a display

How: sumo-gui starts on the bundle's empty net (replay.sumocfg, view.xml); every recorded vehicle is added
through TraCI with a one-edge dummy route and a vType of its recorded length and width, and before every
simulation step it is placed with `vehicle.moveToXY(..., keepRoute=2)` at the pose recorded in steps.csv for
the time that step reaches (SUMO's position is the front bumper, steps.csv holds the centre). The ego's colour
shows its current command (stay / left / right) and turns to the warning colour while a rule is violated or
the emergency brake is active (timeline.json); the planned trajectory, when recorded, is a polyline.
Exit status: 0 done (or the GUI was closed), 2 bad bundle or no display.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import csv
import io
import json
import math
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "BUNDLE_FORMAT", "BUNDLE_VERSION", "COLORS", "Bundle", "BundleError", "NoDisplayError", "Replayer",
    "Status", "StatusTrack", "Plan", "display_problem", "front_bumper", "sumo_angle", "main",
]

BUNDLE_FORMAT = "tprl-replay-bundle"
BUNDLE_VERSION = 1

#: RGB colours shared by sumo-gui (play) and the video: ego by command, warning, other vehicles by role
COLORS: dict[str, tuple[int, int, int]] = {
    "stay": (255, 140, 0),      # the ego's own colour (orange)
    "left": (0, 185, 110),      # executing a change to the left (green)
    "right": (150, 70, 230),    # executing a change to the right (purple)
    "warning": (230, 20, 20),   # a rule is violated or the emergency brake is active (red)
    "target": (0, 110, 255),    # SUMO-driven traffic (blue)
    "plan": (20, 20, 20),       # planned trajectory polyline
}
COMMANDS = ("stay", "left", "right")
VIEW_ID = "View #0"
MOVE_EXACT = 2  # moveToXY keepRoute: keep the exact position (incl. lateral offset)
DEFAULT_WINDOW = (1200, 800)


class BundleError(Exception):
    """A bundle file is missing or unreadable, or SUMO could not replay it; the message names the file."""


class NoDisplayError(BundleError):
    """sumo-gui needs an X display and there is none."""


# ------------------------------------------------------------------------------------------------ geometry
# Copies of tprl_sumo.geometry's front_bumper / sumo_angle: this file is shipped in bundles and must not import
# tprl_sumo (only traci and the standard library).
def front_bumper(x: float, y: float, psi: float, length: float) -> tuple[float, float]:
    """Front-bumper centre [m] (SUMO's vehicle position) of a vehicle centred at (x, y) heading psi [rad]."""
    h = 0.5 * length
    return x + h * math.cos(psi), y + h * math.sin(psi)


def sumo_angle(psi: float) -> float:
    """SUMO angle [deg, clockwise from north] of a heading psi [rad, CCW from +x]."""
    return (90.0 - math.degrees(psi)) % 360.0


# ------------------------------------------------------------------------------------------------- status
@dataclass(frozen=True)
class Status:
    """What the ego shows at one step: its current command, the violated rules, the emergency brake."""

    command: str = "stay"  # 'stay' | 'left' | 'right' (executing a lane change to that side)
    violated: tuple[str, ...] = ()
    emergency_brake: bool = False

    @property
    def warning(self) -> bool:
        return bool(self.violated) or self.emergency_brake

    @property
    def color(self) -> tuple[int, int, int]:
        return COLORS["warning"] if self.warning else COLORS.get(self.command, COLORS["stay"])


class StatusTrack:
    """One ego's status as change points [(step, Status)]: the status of a step is the last point at or before it."""

    def __init__(self, points: Sequence[tuple[int, Status]]) -> None:
        pts = sorted(points, key=lambda p: p[0])
        self.steps = [p[0] for p in pts]
        self.values = [p[1] for p in pts]

    def at(self, step: int) -> Status:
        i = bisect.bisect_right(self.steps, step) - 1
        return self.values[i] if i >= 0 else Status()

    @classmethod
    def from_json(cls, items: Sequence[dict[str, Any]]) -> StatusTrack:
        return cls([(int(d["step"]), Status(str(d.get("command", "stay")), tuple(d.get("violated", ())),
                                            bool(d.get("emergency_brake", False)))) for d in items])


@dataclass(frozen=True)
class Plan:
    """An accepted plan: rear-axle path (x, y) [m] at times t [s], shown from `time` until t[-1]."""

    ego: str
    time: float
    t: tuple[float, ...]
    x: tuple[float, ...]
    y: tuple[float, ...]

    @property
    def end(self) -> float:
        return self.t[-1] if self.t else self.time


# ------------------------------------------------------------------------------------------------- bundle
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BundleError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: not valid JSON ({exc})") from None


@dataclass
class CentrePose:
    """One recorded vehicle pose: body CENTRE (x, y) [m] (steps.csv; SUMO wants the front bumper, see
    `front_bumper`), heading psi [rad, CCW from +x], speed [m/s]."""

    x: float
    y: float
    psi: float
    speed: float


class Bundle:
    """A replay bundle read into memory: manifest, per-step poses, ego status tracks, events and plans."""

    def __init__(self, path: Path, manifest: dict[str, Any], steps: list[int], times: list[float],
                 frames: list[dict[str, CentrePose]], status: dict[str, StatusTrack], events: list[dict[str, Any]],
                 plans: list[Plan]) -> None:
        self.path = path
        self.manifest = manifest
        self.steps = steps  # recorded step numbers, increasing
        self.times = times  # simulated time [s] after each of those steps
        self.frames = frames  # poses of the vehicles present at each step
        self.status = status
        self.events = events
        self.plans = plans
        self.step_length = float(manifest["step_length"])
        self.vehicles: dict[str, dict[str, Any]] = manifest["vehicles"]
        self.egos = [v for v, d in self.vehicles.items() if d.get("role") == "ego"]
        self.boundary = tuple(float(v) for v in manifest["boundary"])
        self.net_file = path / manifest["net"]
        self._plans_by_ego: dict[str, list[Plan]] = {}
        for p in sorted(plans, key=lambda p: p.time):
            self._plans_by_ego.setdefault(p.ego, []).append(p)

    @classmethod
    def load(cls, path: str | Path) -> Bundle:
        """Read and check a bundle directory; raises `BundleError` naming the bad file."""
        p = Path(path)
        if not p.is_dir():
            raise BundleError(f"{p}: no such bundle directory")
        mf_path = p / "bundle.json"
        if not mf_path.exists():
            if (p / "steps.csv").exists() and (p / "meta.json").exists():
                raise BundleError(f"{p} is a recording, not a replay bundle: export it first with "
                                  f"`tprl replay export {p} --out BUNDLE`")
            raise BundleError(f"{mf_path}: missing (not a replay bundle)")
        mf = _read_json(mf_path)
        if not isinstance(mf, dict) or mf.get("format") != BUNDLE_FORMAT:
            raise BundleError(f"{mf_path}: not a {BUNDLE_FORMAT} manifest")
        if int(mf.get("version", 0)) > BUNDLE_VERSION:
            raise BundleError(f"{mf_path}: bundle version {mf.get('version')} is newer than this player "
                              f"(supports {BUNDLE_VERSION})")
        for key in ("step_length", "vehicles", "net", "boundary", "files"):
            if key not in mf:
                raise BundleError(f"{mf_path}: missing key {key!r}")
        net = p / mf["net"]
        if not net.exists():
            raise BundleError(f"{net}: missing")
        steps, times, frames = _read_steps(p / mf["files"].get("steps", "steps.csv"), set(mf["vehicles"]))
        status: dict[str, StatusTrack] = {}
        events: list[dict[str, Any]] = []
        tl_name = mf["files"].get("timeline")
        if tl_name:
            tl = _read_json(p / tl_name)
            try:
                status = {ego: StatusTrack.from_json(items) for ego, items in tl.get("status", {}).items()}
                events = list(tl.get("events", []))
            except (AttributeError, KeyError, TypeError, ValueError) as exc:
                raise BundleError(f"{p / tl_name}: malformed timeline ({exc})") from None
        plans: list[Plan] = []
        pl_name = mf["files"].get("plans")
        if pl_name:
            raw = _read_json(p / pl_name)
            try:
                plans = [Plan(str(d["ego"]), float(d["time"]), tuple(map(float, d["t"])), tuple(map(float, d["x"])),
                              tuple(map(float, d["y"]))) for d in raw]
            except (KeyError, TypeError, ValueError) as exc:
                raise BundleError(f"{p / pl_name}: malformed plans ({exc})") from None
        return cls(p, mf, steps, times, frames, status, events, plans)

    # ----------------------------------------------------------------------------------------- queries
    def index_at(self, t: float) -> int:
        """Index of the recorded step whose time is nearest to t [s]; BundleError outside the recording."""
        lo, hi = self.times[0], self.times[-1]
        tol = 0.5 * self.step_length
        if not lo - tol <= t <= hi + tol:
            raise BundleError(f"time {t:g} s is outside the recording ({lo:g} .. {hi:g} s)")
        i = bisect.bisect_left(self.times, t)
        if i >= len(self.times) or (i > 0 and t - self.times[i - 1] <= self.times[i] - t):
            i -= 1
        return max(i, 0)

    def status_at(self, ego: str, step: int) -> Status:
        track = self.status.get(ego)
        return track.at(step) if track is not None else Status()

    def color(self, vid: str, step: int) -> tuple[int, int, int]:
        """Display colour of a vehicle at a step: egos by status, others by role."""
        if self.vehicles[vid].get("role") == "ego":
            return self.status_at(vid, step).color
        return tuple(self.vehicles[vid].get("color") or COLORS["target"])  # type: ignore[return-value]

    def plan_at(self, ego: str, t: float) -> Plan | None:
        """The latest plan of `ego` made at or before t [s] that has not ended yet."""
        plans = self._plans_by_ego.get(ego, [])
        best = None
        for p in plans:
            if p.time <= t + 1e-9:
                best = p
            else:
                break
        return best if best is not None and t <= best.end + 1e-9 else None


def _read_steps(path: Path, known: set[str]) -> tuple[list[int], list[float], list[dict[str, CentrePose]]]:
    """steps.csv -> (steps, times, frames); rows grouped by step (one frame per recorded step)."""
    try:
        fh = path.open(newline="", encoding="utf-8")
    except FileNotFoundError:
        raise BundleError(f"{path}: missing") from None
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        need = ("step", "time", "id", "x", "y", "psi")
        if header is None or any(c not in header for c in need):
            raise BundleError(f"{path}: header must contain {', '.join(need)} (got {header})")
        col = {c: header.index(c) for c in header}
        i_step, i_t, i_id, i_x, i_y, i_psi = (col[c] for c in need)
        i_v = col.get("speed")
        steps: list[int] = []
        times: list[float] = []
        frames: list[dict[str, CentrePose]] = []
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                step = int(row[i_step])
                t = float(row[i_t])
                vid = row[i_id]
                pose = CentrePose(float(row[i_x]), float(row[i_y]), float(row[i_psi]),
                            float(row[i_v]) if i_v is not None else 0.0)
            except (ValueError, IndexError) as exc:
                raise BundleError(f"{path}:{lineno}: bad row ({exc})") from None
            if vid not in known:
                raise BundleError(f"{path}:{lineno}: vehicle {vid!r} is not in bundle.json")
            if not steps or step != steps[-1]:
                if steps and step < steps[-1]:
                    raise BundleError(f"{path}:{lineno}: step {step} after step {steps[-1]} (rows must be in order)")
                steps.append(step)
                times.append(t)
                frames.append({})
            frames[-1][vid] = pose
    if not steps:
        raise BundleError(f"{path}: no rows")
    return steps, times, frames


# ------------------------------------------------------------------------------------------------- SUMO
def display_problem(command_hint: str) -> str | None:
    """Why sumo-gui cannot open a window here (None when it can); suggests xvfb-run with `command_hint`."""
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        return ("sumo-gui needs an X display and DISPLAY is not set; run it under a virtual display: "
                f"`xvfb-run -a {command_hint}` (Debian/Ubuntu package: xvfb)")
    return None


def _import_traci():
    """traci from the installed `traci` package, else from the eclipse-sumo wheel's tools folder."""
    try:
        import traci

        return traci
    except ImportError:
        pass
    homes = [os.environ.get("SUMO_HOME")]
    try:
        import sumo

        homes.insert(0, sumo.SUMO_HOME)
    except ImportError:
        pass
    for home in filter(None, homes):
        tools = os.path.join(home, "tools")
        if os.path.isdir(os.path.join(tools, "traci")):
            sys.path.append(tools)
            import traci

            return traci
    raise BundleError("cannot import traci: `pip install eclipse-sumo traci` (or set SUMO_HOME)")


def _sumo_gui() -> str:
    """Path of sumo-gui: the eclipse-sumo wheel's, else $SUMO_HOME/bin, else PATH."""
    homes = []
    try:
        import sumo

        homes.append(sumo.SUMO_HOME)
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(os.environ["SUMO_HOME"])
    for home in homes:
        for name in ("sumo-gui", "sumo-gui.exe"):
            cand = os.path.join(home, "bin", name)
            if os.path.exists(cand):
                return cand
    return "sumo-gui"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return int(s.getsockname()[1])


class Replayer:
    """Drives sumo-gui through one replay of a bundle (usable as a context manager).

    Args:
        bundle: the loaded bundle.
        begin, end: replay only this time window [s] (default: the whole recording).
        delay: sumo-gui delay [ms per simulated second]: 1000 = real time (the bundle's view file), 0 = as fast
            as possible; None keeps the view file's.
        window_size: sumo-gui window (width, height) [px]; screenshots have the size of its drawing area.
        track: a vehicle id for the view to follow.
        quit_at_end: close sumo-gui when the replay ends (else it stays open until the user closes it).
        log: print timeline events as they happen.
    """

    def __init__(self, bundle: Bundle, *, begin: float | None = None, end: float | None = None,
                 delay: float | None = None, window_size: tuple[int, int] = DEFAULT_WINDOW,
                 track: str | None = None, quit_at_end: bool = True, log: bool = False) -> None:
        self.bundle = bundle
        self.i0 = bundle.index_at(begin) if begin is not None else 0
        self.i1 = bundle.index_at(end) if end is not None else len(bundle.steps) - 1
        if self.i1 < self.i0:
            raise BundleError(f"--end {end} is before --begin {begin}")
        if track is not None and track not in bundle.vehicles:
            raise BundleError(f"--track {track!r}: no such vehicle (have {', '.join(bundle.vehicles)})")
        self.delay = delay
        self.window_size = window_size
        self.track = track
        self.quit_at_end = quit_at_end
        self.log = log
        self.conn = None  # the traci Connection once started
        self._proc: subprocess.Popen | None = None
        self._stderr = None
        self._present: set[str] = set()
        self._colors: dict[str, tuple[int, int, int]] = {}
        self._plans: dict[str, Plan | None] = {}
        self._route = "tprl_replay_route"
        self._next_event = 0
        self._tracking = False

    # ------------------------------------------------------------------------------------------- start
    def start(self) -> None:
        """Launch sumo-gui on the bundle and connect; BundleError when it cannot start."""
        problem = display_problem(f"python {self.bundle.path / 'play.py'}")
        if problem:
            raise NoDisplayError(problem)
        traci = _import_traci()
        b = self.bundle
        begin = b.times[self.i0] - b.step_length
        port = _free_port()
        cmd = [_sumo_gui(), "-c", str(b.path / b.manifest["files"]["sumocfg"]),
               "--begin", f"{begin:.6f}", "--start", "--window-size", f"{self.window_size[0]},{self.window_size[1]}",
               "--remote-port", str(port)]
        if self.quit_at_end:
            cmd.append("--quit-on-end")
        if self.delay is not None:
            cmd += ["--delay", f"{self.delay:g}"]
        self._stderr = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._stderr)
        except OSError as exc:
            raise BundleError(f"cannot run sumo-gui ({cmd[0]}): {exc}; `pip install eclipse-sumo`") from None
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # traci prints every connection retry
                self.conn = traci.connect(port, numRetries=600, proc=self._proc, waitBetweenRetries=0.1)
        except Exception as exc:  # traci raises its own exception types
            raise BundleError(f"sumo-gui did not start ({exc}){self._sumo_says()}") from None
        self._setup()

    def _sumo_says(self) -> str:
        """The tail of sumo-gui's stderr, for error messages."""
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0)
            text = self._stderr.read().decode("utf-8", "replace").strip()
        except (OSError, ValueError):
            return ""
        lines = [ln for ln in text.splitlines() if "Fontconfig" not in ln]
        return ("; sumo-gui said:\n  " + "\n  ".join(lines[-8:])) if lines else ""

    def _setup(self) -> None:
        c = self.conn
        b = self.bundle
        edges = [e for e in c.edge.getIDList() if not e.startswith(":")]
        if not edges:
            raise BundleError(f"{b.net_file}: the net has no edges")
        c.route.add(self._route, [edges[0]])
        for vid, spec in b.vehicles.items():
            vt = "tprl_vt_" + vid
            c.vehicletype.copy("DEFAULT_VEHTYPE", vt)
            c.vehicletype.setLength(vt, float(spec["length"]))
            c.vehicletype.setWidth(vt, float(spec["width"]))
            c.vehicletype.setMinGap(vt, 0.0)
            c.vehicletype.setColor(vt, (*b.color(vid, b.steps[self.i0]), 255))
        xmin, ymin, xmax, ymax = b.boundary
        mx, my = 0.05 * (xmax - xmin), 0.05 * (ymax - ymin)
        c.gui.setBoundary(VIEW_ID, xmin - mx, ymin - my, xmax + mx, ymax + my)
        if self.track:
            c.gui.setZoom(VIEW_ID, 3.0 * c.gui.getZoom(VIEW_ID))  # following one vehicle: a closer view
        self._tracking = False
        t0 = b.times[self.i0]
        while self._next_event < len(b.events) and float(b.events[self._next_event]["time"]) < t0 - 1e-9:
            self._next_event += 1

    # -------------------------------------------------------------------------------------------- steps
    def _apply(self, i: int) -> None:
        """Place every vehicle at its pose of recorded step index i (before the step that reaches its time)."""
        c = self.conn
        b = self.bundle
        step = b.steps[i]
        frame = b.frames[i]
        for vid in self._present - frame.keys():
            c.vehicle.remove(vid)
            self._present.discard(vid)
            self._colors.pop(vid, None)
        for vid, pose in frame.items():
            spec = b.vehicles[vid]
            if vid not in self._present:
                c.vehicle.add(vid, self._route, typeID="tprl_vt_" + vid, depart="now")
                c.vehicle.setSpeedMode(vid, 0)
                c.vehicle.setLaneChangeMode(vid, 0)
                self._present.add(vid)
            fx, fy = front_bumper(pose.x, pose.y, pose.psi, float(spec["length"]))
            c.vehicle.moveToXY(vid, "", -1, fx, fy, sumo_angle(pose.psi), MOVE_EXACT)
            col = b.color(vid, step)
            if self._colors.get(vid) != col:
                c.vehicle.setColor(vid, (*col, 255))
                self._colors[vid] = col
        self._update_plans(b.times[i])

    def _update_plans(self, t: float) -> None:
        c = self.conn
        for ego in self.bundle.egos:
            plan = self.bundle.plan_at(ego, t)
            if plan is self._plans.get(ego):
                continue
            pid = "tprl_plan_" + ego
            if self._plans.get(ego) is not None:
                c.polygon.remove(pid)
            if plan is not None and len(plan.x) >= 2:
                k = max(1, len(plan.x) // 100)  # a polyline of at most ~100 points is plenty on screen
                shape = list(zip(plan.x[::k], plan.y[::k]))
                if shape[-1] != (plan.x[-1], plan.y[-1]):
                    shape.append((plan.x[-1], plan.y[-1]))
                c.polygon.add(pid, shape, (*COLORS["plan"], 255), fill=False, polygonType="plan", layer=100,
                              lineWidth=0.03)
            else:
                plan = None
            self._plans[ego] = plan

    def _log_events(self, t: float) -> None:
        ev = self.bundle.events
        while self._next_event < len(ev) and float(ev[self._next_event]["time"]) <= t + 1e-9:
            if self.log:
                print(describe_event(ev[self._next_event]), flush=True)
            self._next_event += 1

    def run(self) -> Iterator[tuple[int, float]]:
        """Replay the window step by step; yields (recorded step, simulated time [s]) after each step."""
        for i in range(self.i0, self.i1 + 1):
            yield self.step(i)

    def step(self, i: int) -> tuple[int, float]:
        """Apply recorded step index i and advance SUMO to its time."""
        b = self.bundle
        try:
            self._apply(i)
            self.conn.simulationStep()
        except _traci_command_errors() as exc:
            raise BundleError(f"SUMO refused the replay of step {b.steps[i]} (t = {b.times[i]:g} s): {exc}"
                              f"{self._sumo_says()}") from None
        t = self.conn.simulation.getTime()
        for vid in self.conn.simulation.getArrivedIDList():  # SUMO ended a vehicle's dummy route: add it again
            self._present.discard(vid)
            self._colors.pop(vid, None)
        if self.track and not self._tracking and self.track in self._present:
            self.conn.gui.trackVehicle(VIEW_ID, self.track)  # possible once SUMO has inserted it
            self._tracking = True
        if abs(t - b.times[i]) > 0.5 * b.step_length:
            raise BundleError(f"SUMO is at t = {t:g} s but the recording's step {b.steps[i]} is at "
                              f"{b.times[i]:g} s (steps.csv has a gap or a different step length)")
        self._log_events(t)
        return b.steps[i], t

    def screenshot(self, path: str | Path, timeout: float = 30.0) -> Path:
        """Replay the window and write a screenshot of its last step (`end`); returns the file's path.

        sumo-gui takes a requested screenshot when it draws after the next simulation step, so it is requested
        before the step that reaches `end`, then the file is awaited. Start one step earlier (`begin`) so that
        the vehicles exist and a tracked one is followed when the picture is taken.
        """
        out = Path(path).resolve()
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.exists():
            out.unlink()
        for i in range(self.i0, self.i1):
            self.step(i)
        pose = self.bundle.frames[self.i1].get(self.track) if self.track else None
        if pose is not None:  # tracking follows one step late: centre on the pose of the picture
            fx, fy = front_bumper(pose.x, pose.y, pose.psi, float(self.bundle.vehicles[self.track]["length"]))
            self.conn.gui.setOffset(VIEW_ID, fx, fy)
        self.conn.gui.screenshot(VIEW_ID, str(out))
        self.step(self.i1)
        deadline = time.monotonic() + timeout
        last = -1
        while time.monotonic() < deadline:
            size = out.stat().st_size if out.exists() else -1
            if size > 0 and size == last:
                return out
            last = size
            time.sleep(0.1)
        raise BundleError(f"sumo-gui did not write the screenshot {out} within {timeout:g} s{self._sumo_says()}")

    # ---------------------------------------------------------------------------------------- shutdown
    def close(self) -> None:
        """Close the TraCI connection (sumo-gui quits with --quit-on-end, else when its window is closed)."""
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:  # the GUI may already be gone
                pass
            self.conn = None
        if self._proc is not None:
            try:
                self._proc.wait(timeout=None if not self.quit_at_end else 30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def __enter__(self) -> Replayer:
        if self.conn is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def describe_event(ev: dict[str, Any]) -> str:
    """One line for a timeline event (see timeline.json in the bundle README)."""
    t = float(ev.get("time", 0.0))
    kind = ev.get("kind", "?")
    who = ev.get("ego", "")
    end = ev.get("end")
    span = f" until {float(end):.2f} s" if end is not None and float(end) > t else ""
    if kind == "violation":
        return f"t={t:8.2f} s  {who}: rule {ev.get('rule')} violated{span}"
    if kind == "command":
        acc = "accepted" if ev.get("accepted") else f"refused ({ev.get('detail') or 'no reason'})"
        rep = f" x{ev['count']}" if int(ev.get("count", 1)) > 1 else ""
        return f"t={t:8.2f} s  {who}: command {ev.get('command')} {acc}{rep}"
    if kind == "lane_change_completed":
        return f"t={t:8.2f} s  {who}: lane change completed ({ev.get('detail', '')})"
    if kind == "emergency_brake":
        why = f" ({ev['detail']})" if ev.get("detail") else ""
        return f"t={t:8.2f} s  {who}: EMERGENCY BRAKE{why}{span}"
    if kind == "collision":
        return f"t={t:8.2f} s  collision {ev.get('a')} - {ev.get('b')} ({ev.get('source', '')})"
    return f"t={t:8.2f} s  {who}: {kind} {ev.get('detail', '')}".rstrip()


# --------------------------------------------------------------------------------------------------- main
def _window(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTH,HEIGHT in pixels, got {text!r}") from None
    if w < 100 or h < 100:
        raise argparse.ArgumentTypeError(f"window must be at least 100x100 px, got {text!r}")
    return w, h


def add_play_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `play` (shared by `tprl replay play` and the bundle's play.py)."""
    p.add_argument("--screenshot", metavar="FILE", default=None,
                   help="write a sumo-gui screenshot (png, jpg, svg, pdf by extension) at --at T and exit")
    p.add_argument("--at", type=float, default=None, metavar="T", help="simulated time of the screenshot [s]")
    p.add_argument("--begin", type=float, default=None, metavar="T", help="start the replay at T [s]")
    p.add_argument("--end", type=float, default=None, metavar="T", help="stop the replay at T [s]")
    p.add_argument("--speed", type=float, default=None,
                   help="playback speed (1 = real time, the default; 0 = as fast as possible)")
    p.add_argument("--window-size", type=_window, default=DEFAULT_WINDOW, metavar="W,H",
                   help=f"sumo-gui window [px] (default {DEFAULT_WINDOW[0]},{DEFAULT_WINDOW[1]})")
    p.add_argument("--track", default=None, metavar="VEHICLE", help="let the view follow this vehicle")
    p.add_argument("--keep-open", action="store_true", help="leave sumo-gui open when the replay ends")
    p.add_argument("--quiet", action="store_true", help="do not print timeline events while playing")


def play(
    bundle_dir: str | Path,
    *,
    screenshot: str | Path | None = None,
    at: float | None = None,
    begin: float | None = None,
    end: float | None = None,
    speed: float | None = None,
    window_size: tuple[int, int] = DEFAULT_WINDOW,
    track: str | None = None,
    keep_open: bool = False,
    quiet: bool = False,
    command_hint: str = "python play.py",
) -> str:
    """Replay a bundle in sumo-gui (whole, or --begin..--end), or write one screenshot at `at` [s].

    `speed` 1 = real time (the view file's delay), 0 = as fast as possible. Returns a one-line summary;
    raises `NoDisplayError` (suggesting `xvfb-run -a COMMAND_HINT`) or `BundleError`.
    """
    if (screenshot is None) != (at is None):
        raise BundleError("--screenshot FILE and --at T go together")
    if speed is not None and speed < 0:
        raise BundleError(f"--speed must be >= 0 (got {speed})")
    problem = display_problem(command_hint)
    if problem:
        raise NoDisplayError(problem)
    bundle = Bundle.load(bundle_dir)
    if screenshot is not None:
        j = bundle.index_at(at)
        rp = Replayer(bundle, begin=bundle.times[max(j - 1, 0)], end=at, delay=0, window_size=window_size,
                      track=track)
        with _traci_errors_as_bundle_errors(), rp:
            out = rp.screenshot(screenshot)
        return f"screenshot at t = {bundle.times[rp.i1]:g} s: {out}"
    delay = None if speed is None else (0.0 if speed == 0 else 1000.0 / speed)
    rp = Replayer(bundle, begin=begin, end=end, delay=delay, window_size=window_size, track=track,
                  quit_at_end=not keep_open, log=not quiet)
    fatal = _fatal_traci_errors()
    n = 0
    with _traci_errors_as_bundle_errors(), rp:
        try:
            for _ in rp.run():
                n += 1
        except fatal:
            return f"sumo-gui was closed; replay stopped after {n} steps{rp._sumo_says()}"
    return f"replayed {n} steps (t = {bundle.times[rp.i0]:g} .. {bundle.times[rp.i1]:g} s)"


@contextlib.contextmanager
def _traci_errors_as_bundle_errors() -> Iterator[None]:
    """A refused TraCI command (bad vehicle id, ...) becomes a BundleError (exit status 2, no traceback)."""
    try:
        yield
    except _traci_command_errors() as exc:
        raise BundleError(f"SUMO refused a TraCI command: {exc}") from None


def _traci_command_errors() -> tuple[type[BaseException], ...]:
    """traci's non-fatal command error (a refused moveToXY, add, ...)."""
    try:
        from traci.exceptions import TraCIException

        return (TraCIException,)
    except ImportError:
        return ()


def _fatal_traci_errors() -> tuple[type[BaseException], ...]:
    try:
        from traci.exceptions import FatalTraCIError

        return (FatalTraCIError,)
    except ImportError:
        return ()


def main(argv: Sequence[str] | None = None) -> int:
    here = Path(__file__).resolve().parent
    p = argparse.ArgumentParser(prog="play.py", description="Replay this tprl-sumo bundle in sumo-gui.")
    p.add_argument("bundle", nargs="?", default=str(here), help="bundle directory (default: this file's folder)")
    add_play_arguments(p)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = p.parse_args(argv)
    hint = shlex.join(["python", str(Path(__file__).resolve()), *argv])
    try:
        print(play(args.bundle, screenshot=args.screenshot, at=args.at, begin=args.begin, end=args.end,
                   speed=args.speed, window_size=args.window_size, track=args.track, keep_open=args.keep_open,
                   quiet=args.quiet, command_hint=hint))
        return 0
    except BundleError as exc:
        print(f"play.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("play.py: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
