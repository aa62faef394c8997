"""A SUMO simulation of one scenario: start, step, reload between episodes, close.

Two backends with one API: `libsumo` (in-process, fast; one simulation per process, a C++ singleton, so a
second open libsumo session raises `SimulationError`; parallel work uses processes) and `traci` (SUMO in a
child process over a socket, ~30x slower per call, any number per process: for tests that interleave two
simulations, such as PettingZoo's seed test). SUMO options are sized for model cars: the scenario's step length, 4-digit
precision, collisions reported (not teleported), no teleports for waiting vehicles.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import sumo

from tprl_sumo.errors import DisplayError, SimulationError
from tprl_sumo.scenario import Scenario

__all__ = ["SumoSession", "display_available", "sumo_binary"]

_ACTIVE: SumoSession | None = None

ROLE_COLORS = {"target": "0,110,255", "ego": "255,140,0"}
BACKENDS = ("libsumo", "traci")


def _traci_errors() -> tuple[type[Exception], ...]:
    import libsumo
    from traci.exceptions import TraCIException

    return (libsumo.TraCIException, TraCIException)


#: TraCI command errors of either backend
TRACI_ERRORS = _traci_errors()


def sumo_binary(gui: bool = False) -> str:
    """Path of the `sumo` / `sumo-gui` binary inside the eclipse-sumo wheel."""
    name = "sumo-gui" if gui else "sumo"
    path = Path(sumo.SUMO_HOME) / "bin" / name
    return str(path) if path.exists() else name


def display_available() -> bool:
    """True when an X display is set (libsumo with the GUI kills the process without one)."""
    return bool(os.environ.get("DISPLAY"))


#: edges in a looping vehicle's SUMO route: the World slides this window along the lap at every new edge.
#: Three edges: the crossroad's test lap repeats no edge within three consecutive edges.
ROUTE_WINDOW = 3


def write_routes(sc: Scenario, path: Path) -> None:
    """SUMO route file for the scenario's vehicles: one vType each (size, dynamics), loops unrolled."""
    lines = ["<routes>"]
    for v in sorted(sc.vehicles, key=lambda v: (v.depart_time, v.id)):
        color = v.color or ROLE_COLORS[v.role]
        lines.append(
            f'  <vType id={quoteattr("vt_" + v.id)} length="{v.length}" width="{v.width}" minGap="{v.min_gap}" '
            f'accel="{v.max_accel}" decel="{v.max_decel}" emergencyDecel="{v.emergency_decel}" '
            f'apparentDecel="{v.max_decel}" maxSpeed="{v.desired_speed}" speedFactor="1" speedDev="0" sigma="0" '
            f'tau="{v.tau}" minGapLat="0.05" color="{color}" guiShape="passenger" '
            f'lcStrategic="1.0" lcCooperative="1.0" lcSpeedGain="1.0" lcKeepRight="1.0"/>'
        )
        edges = list(v.route)
        if v.loop:
            edges = [edges[k % len(edges)] for k in range(ROUTE_WINDOW)]  # slid along by the World
        lines.append(
            f'  <vehicle id={quoteattr(v.id)} type={quoteattr("vt_" + v.id)} depart="{v.depart_time:.3f}" '
            f'departLane="{v.lane}" departPos="{v.depart_pos}" departSpeed="{v.depart_speed}">'
        )
        lines.append(f'    <route edges="{" ".join(edges)}"/>')
        lines.append("  </vehicle>")
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


class SumoSession:
    """Owns the process's libsumo simulation for one scenario.

    Args:
        scenario: the validated scenario.
        gui: run sumo-gui (needs a DISPLAY; checked first).
        fcd_file: write SUMO FCD output (x, y, angle, speed, lane, pos per step) here.
        extra_args: more SUMO options (appended after the scenario's `sumo.extra_args`).
        backend: `libsumo` (default) or `traci`.
    """

    def __init__(
        self,
        scenario: Scenario,
        gui: bool = False,
        fcd_file: str | Path | None = None,
        extra_args: tuple[str, ...] = (),
        backend: str = "libsumo",
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)} (got {backend!r})")
        self.backend = backend
        self.scenario = scenario
        self.gui = gui
        self.fcd_file = Path(fcd_file) if fcd_file else None
        self.extra_args = tuple(extra_args)
        self._tmp: Path | None = None
        self._open = False
        self.seed = scenario.seed
        self.step_count = 0
        self._time: float | None = None  # SUMO's time, read once per step (see `time`)
        if backend == "libsumo":
            import libsumo

            self.traci = libsumo
        else:
            self.traci = None  # a traci Connection once started

    # ------------------------------------------------------------------------------------------ lifecycle
    def _args(self, seed: int) -> list[str]:
        sc = self.scenario
        assert self._tmp is not None
        args = [
            "-n", str(sc.net_file),
            "-r", str(self._tmp / "vehicles.rou.xml"),
            "--step-length", repr(sc.step_length),
            "--seed", str(seed),
            "--precision", "4",
            "--collision.action", "warn",
            "--collision.check-junctions", "true",
            "--collision.mingap-factor", "0",
            "--time-to-teleport", "-1",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            "--default.action-step-length", repr(sc.step_length),
        ]
        if self.fcd_file is not None:
            self.fcd_file.parent.mkdir(parents=True, exist_ok=True)
            args += ["--fcd-output", str(self.fcd_file), "--fcd-output.acceleration", "true"]
        if self.gui:
            args += ["-S", "-Q"]
        return args + list(sc.sumo_args) + list(self.extra_args)

    def start(self, seed: int | None = None) -> None:
        """Start SUMO; raises `SimulationError` if this process already runs one."""
        global _ACTIVE
        if self.backend == "libsumo" and _ACTIVE is not None and _ACTIVE is not self:
            raise SimulationError(
                "a libsumo simulation is already open in this process (libsumo allows one per process); "
                "close it first or run the second one in another process"
            )
        if self._open:
            raise SimulationError("this session is already started; use reload() for a new episode")
        if self.gui and not display_available():
            raise DisplayError("sumo-gui needs an X display and DISPLAY is not set; run under `xvfb-run -a ...`")
        self.seed = self.scenario.seed if seed is None else int(seed)
        self._tmp = Path(tempfile.mkdtemp(prefix="tprl_sumo_"))
        write_routes(self.scenario, self._tmp / "vehicles.rou.xml")
        cmd = [sumo_binary(self.gui)] + self._args(self.seed)
        try:
            if self.backend == "libsumo":
                self.traci.start(cmd)
            else:
                import traci

                label = f"tprl-{id(self)}"
                traci.start(cmd, label=label)
                self.traci = traci.getConnection(label)
        except Exception as exc:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
            raise SimulationError(f"SUMO failed to start for scenario {self.scenario.name!r}: {exc}") from exc
        self._open = True
        if self.backend == "libsumo":
            _ACTIVE = self
        self.step_count = 0
        self._time = None

    def reload(self, seed: int | None = None) -> None:
        """Restart the scenario from t=0 in place (`libsumo.load`, cheaper than close + start)."""
        if not self._open:
            self.start(seed)
            return
        self.seed = self.scenario.seed if seed is None else int(seed)
        self.traci.load(self._args(self.seed))
        self.step_count = 0
        self._time = None

    def step(self) -> None:
        """Advance one simulation step."""
        self.traci.simulationStep()
        self.step_count += 1
        self._time = None

    @property
    def time(self) -> float:
        """Simulated time [s]: SUMO's, asked once per step (the World, the drivers, the rule book and the env each
        read it every step) and kept until the session steps, starts or reloads."""
        t = self._time
        if t is None:
            t = self._time = self.traci.simulation.getTime()
        return t

    def close(self) -> None:
        """Close SUMO (flushes FCD output) and remove temporary files. Safe to call twice."""
        global _ACTIVE
        if self._open:
            try:
                self.traci.close()
            finally:
                self._open = False
                if _ACTIVE is self:
                    _ACTIVE = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    @property
    def is_open(self) -> bool:
        return self._open

    def __enter__(self) -> SumoSession:
        if not self._open:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
