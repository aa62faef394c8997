"""`tprl bench serve`: round-trip latency of the decision server (`tprl serve`) per control step, with 1 and 8
concurrent clients on loopback.

The frames come from an in-process rule-policy run of the scenario (libsumo), recorded from the ego's departure:
every other vehicle's front bumper, speed and acceleration per step, the ego's SUMO reading at departure. Each
client replays them through its own session and closes the loop on the ego (it sends back the pose the server
gave it, so the served ego drives exactly as in process, lane changes included); it repeats the run `repeats`
times, a new session each time. The server is `tprl serve` in a child process (as deployed); the clients are
threads of this process, timing each step on their side from sending the frame to the reply parsed. By default
each client keeps pace with the clock (a frame every step length of wall time, as a simulator or a car in real
time; `speedup` divides the period), and the clients start evenly spread over one run, since they replay the
same run and would otherwise all plan at the same moment; `speedup=None` sends as fast as the replies come, all
clients at once, which saturates the server and measures its queue rather than a step.

Steps are split into `plan` steps (the policy asked for a lane change and the planner ran: accepted, or refused
with `no path`, `timeout`, `unsafe` or `off road`) and `other` steps. Figures per client count: median, p99 and
max [ms], and the steps measured.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm import tqdm

from tprl_sumo.bridge.client import ServeClient
from tprl_sumo.bridge.protocol import VehicleIn
from tprl_sumo.child_process import stop_process
from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import Outcome, Refusal
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.world import World

__all__ = ["bench_serve", "record_frames", "TARGETS_MS"]

#: the issue's targets [ms]: p99 of a step with a new plan, median of the other steps
TARGETS_MS = {"plan_p99": 20.0, "other_median": 2.0}
#: outcomes of a command for which the planner ran
PLANNER_RAN = {str(Outcome.ACCEPTED), str(Refusal.NO_PATH), str(Refusal.TIMEOUT), str(Refusal.UNSAFE),
               str(Refusal.OFF_ROAD)}


def record_frames(scenario: Scenario, steps: int) -> list[tuple[float, list[VehicleIn]]]:
    """`steps` frames of an in-process rule-policy run from the first ego's departure: (time [s], the vehicles
    without a driven ego's pose); the egos' entries are their SUMO readings at departure only."""
    egos = {v.id for v in scenario.egos}
    world = World(scenario, {vid: PlannerDriver(policy=RulePolicy()) for vid in egos})
    frames: list[tuple[float, list[VehicleIn]]] = []
    seen: set[str] = set()

    def record(w: World) -> None:
        tv = w.traci.vehicle
        present = list(tv.getIDList())
        if not frames and not egos & set(present):
            return
        vehicles = []
        for vid in present:
            if vid in egos and vid in seen:
                continue  # its pose comes from the server
            x, y = tv.getPosition(vid)
            vehicles.append(VehicleIn(vid, x, y, tv.getSpeed(vid), accel=tv.getAcceleration(vid)))
            if vid in egos:
                seen.add(vid)
        frames.append((w.time, vehicles))

    world.listeners.append(record)
    try:
        world.reset(scenario.seed)
        while len(frames) < steps:
            if world.episode_over():
                raise UserError(f"scenario {scenario.name!r}: the episode ended before {steps} steps were recorded")
            world.step()
    finally:
        world.close()
    return frames


def _client(address: tuple[str, int], frames: list[tuple[float, list[VehicleIn]]], repeats: int,
            period: float | None, offset: float, plan_ms: list[float], other_ms: list[float], bar: tqdm,
            errors: list[BaseException]) -> None:
    try:
        time.sleep(offset)
        for _ in range(repeats):
            client = ServeClient(*address)
            poses: dict[str, VehicleIn] = {}
            start = time.perf_counter()
            for k, (t, vehicles) in enumerate(frames):
                if period is not None:  # paced: frame k at start + k periods (at once when behind)
                    wait = start + k * period - time.perf_counter()
                    if wait > 0:
                        time.sleep(wait)
                frame = vehicles + list(poses.values())
                t0 = time.perf_counter()
                reply = client.step(t, frame)
                dt = (time.perf_counter() - t0) * 1e3
                planned = any(e.command != "stay" and e.reason in PLANNER_RAN for e in reply.egos)
                (plan_ms if planned else other_ms).append(dt)
                poses = {e.id: VehicleIn(e.id, e.pose.x, e.pose.y, e.pose.speed, psi=e.pose.psi) for e in reply.egos}
                bar.update(1)
            client.close()
    except BaseException as exc:  # reported by the main thread
        errors.append(exc)


def _summary(ms: list[float]) -> dict[str, Any]:
    if not ms:
        return {"steps": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    a = np.asarray(ms)
    return {"steps": int(len(a)), "median_ms": round(float(np.median(a)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3), "max_ms": round(float(a.max()), 3)}


def _start_server(scenario: Scenario, policy: str, processes: int) -> tuple[subprocess.Popen, tuple[str, int]]:
    arg = str(scenario.path) if scenario.path else scenario.name
    err = tempfile.TemporaryFile(mode="w+")  # (a pipe nobody reads would block the server once it is full)
    proc = subprocess.Popen([sys.executable, "-m", "tprl_sumo.cli", "serve", "--scenario", arg, "--policy", policy,
                             "--port", "0", "--processes", str(processes)], stdout=subprocess.PIPE,
                            stderr=err, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    m = re.search(r" on ([\d.]+):(\d+) ", line)
    if not m:
        proc.kill()
        proc.wait()
        err.seek(0)
        raise UserError(f"tprl serve did not start: {line.strip()} {err.read().strip()}")
    err.close()  # (the child keeps its own descriptor)
    return proc, (m.group(1), int(m.group(2)))


def bench_serve(scenario: Scenario, steps: int = 900, repeats: int = 10, clients: Sequence[int] = (1, 8),
                policy: str = "rule", speedup: float | None = 1.0, seed: int = 0, processes: int = 0,
                progress: bool = True) -> dict[str, Any]:
    """Round-trip latency per control step [ms] for each client count (see the module docstring). `speedup`:
    each client sends a frame every step_length / speedup seconds of wall time (1: real time, as a simulator or
    car in step with the clock), None: as fast as the replies come (the server saturated: queueing). Paced
    clients start evenly spread over one run (plus a jitter of up to one period from `seed`). `processes`: the
    server's `--processes` (0: its sessions in threads of one process)."""
    if steps < 1 or repeats < 1 or not clients or min(clients) < 1:
        raise UserError(f"bench serve: steps, repeats and client counts must be >= 1 (got {steps}, {repeats}, "
                        f"{list(clients)})")
    if speedup is not None and not speedup > 0:
        raise UserError(f"bench serve: --speedup must be > 0 (got {speedup!r})")
    period = None if speedup is None else scenario.step_length / speedup
    rng = np.random.default_rng(seed)
    frames = record_frames(scenario, steps)
    proc, address = _start_server(scenario, policy, processes)
    rows = []
    try:
        for n in clients:
            plan_ms: list[float] = []
            other_ms: list[float] = []
            errors: list[BaseException] = []
            with tqdm(total=n * repeats * len(frames), unit="step", disable=not progress, leave=False,
                      desc=f"{n} client(s)") as bar:
                # paced: client i starts i / n of a run later (plus up to one period), so that the clients' lane
                # changes do not coincide by construction (they replay the same run); free: all at once
                run_s = len(frames) * (period or 0.0)
                offsets = [i * run_s / n + float(rng.uniform(0.0, period or 0.0)) for i in range(n)]
                threads = [threading.Thread(target=_client, args=(address, frames, repeats, period, float(offsets[i]),
                                                                   plan_ms, other_ms, bar, errors))
                           for i in range(n)]
                t0 = time.perf_counter()
                for th in threads:
                    th.start()
                for th in threads:
                    th.join()
                wall = time.perf_counter() - t0
            if errors:
                raise errors[0]
            rows.append({"clients": n, "plan": _summary(plan_ms), "other": _summary(other_ms),
                         "steps_per_s": round((len(plan_ms) + len(other_ms)) / wall, 1)})
    finally:
        stop_process(proc)
    return {"scenario": scenario.name, "policy": policy, "steps": len(frames), "repeats": repeats,
            "speedup": speedup, "frame_period_ms": None if period is None else round(period * 1e3, 3),
            "server_processes": processes,
            "targets_ms": TARGETS_MS, "rows": rows,
            "note": "server: `tprl serve` in a child process; clients: threads of this one; figures over all steps "
                    "of all clients of a row"}
