"""`tprl bench env`: the full stack (rule policy + hybrid A* + MPC + emergency brake + SUMO) vs bare SUMO.

Each repeat measures, one simulation after the other (libsumo runs one per process):

1. bare SUMO: `simulationStep` only, no Python per step (the ceiling);
2. the World with planner drivers that ask the rule policy themselves (`PlannerDriver(policy=RulePolicy())`),
   split into SUMO's step, the driver (of which planning and MPC) and the rest of the World; then, untimed,
   the same drive again with SUMO's writes recorded (moveToXY, setPreviousSpeed, setRoute), and those writes
   replayed from the same start with nothing but `simulationStep` in between: the *override floor*, what SUMO
   itself costs per step with the egos overridden, whatever Python drives them; and the drivers' poses handed
   back to `World.step` from the same start by drivers that cost nothing: the *World alone* (`world_only_*`),
   what the stack costs without its drivers;
3. the same rule-policy drive through the env that training and evaluation use: a `TPRLParallelEnv`, variant
   `no-skip`, the rule policy choosing every step's action as `tprl evaluate rule` does; on top of the World
   this adds the rule book (labels + LTL monitors + rewards), observations and infos.

All three start once every vehicle has departed. Keys `sim_steps_per_s`, `ratio`, `breakdown_us_per_step` are
the World run (2), `env_*` the env run (3); ratios are to bare SUMO of the same repeats, `ratio_to_floor` to
the override floor.
"""

from __future__ import annotations

import resource
import statistics
import time
from typing import Any

from tprl_sumo.bench.sim import bare_sumo_steps_per_s
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.world import World

__all__ = ["ENV_VARIANT", "bench_env"]

#: the env variant of the env run: one env step = one simulation step, a command every step
ENV_VARIANT = "no-skip"


class _Timed:
    """Wraps a callable and accumulates its wall time [s]."""

    def __init__(self, fn) -> None:
        self.fn, self.total = fn, 0.0

    def __call__(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.total += time.perf_counter() - t0


def _world_run(scenario: Scenario, steps: int) -> tuple[float, float, dict[str, Any]]:
    """Bare SUMO steps/s, full-stack World steps/s and the World run's split, on one World."""
    egos = [v.id for v in scenario.egos]
    world = World(scenario, {vid: PlannerDriver(policy=RulePolicy()) for vid in egos})
    try:
        world.reset_until_departed()
        bare = bare_sumo_steps_per_s(world, steps)

        drivers = {vid: PlannerDriver(policy=RulePolicy()) for vid in egos}
        world.drivers.update(drivers)
        world.reset_until_departed()
        sumo_step = _Timed(world.session.traci.simulationStep)
        world.session.traci.simulationStep = sumo_step  # type: ignore[assignment]
        ctl = {vid: _Timed(d.control) for vid, d in drivers.items()}
        for vid, d in drivers.items():
            d.control = ctl[vid]  # type: ignore[method-assign]
        n_plans0 = {vid: len(d.plan_ms) for vid, d in drivers.items()}
        try:
            t0 = time.perf_counter()
            for _ in range(steps):
                world.step()
            wall = time.perf_counter() - t0
        finally:
            world.session.traci.simulationStep = sumo_step.fn  # type: ignore[assignment]
        plan_s = sum(sum(d.plan_ms[n_plans0[v]:]) for v, d in drivers.items()) / 1e3
        mpc_n = sum(len(d.mpc_ms) for d in drivers.values())
        mpc_s = sum(sum(d.mpc_ms) for d in drivers.values()) / 1e3
        driver_s = sum(c.total for c in ctl.values())
        floor, world_only = _replays(world, egos, steps)
        parts = {
            "override_floor_us": 1e6 / floor,
            "world_only_us": 1e6 / world_only,
            "sumo_step_us": sumo_step.total / steps * 1e6,
            "driver_us": driver_s / steps * 1e6,
            "planner_us": plan_s / steps * 1e6,
            "mpc_us": mpc_s / steps * 1e6,
            "mpc_solves": mpc_n,
            "world_rest_us": (wall - sumo_step.total - driver_s) / steps * 1e6,
            "lane_changes": sum(d.lane_changes_completed for d in drivers.values()),
            "collisions": len(world.collisions),
        }
    finally:
        world.close()
    return bare, steps / wall, parts


#: the TraCI vehicle calls by which the World writes an overridden ego's state into SUMO
_OVERRIDE_WRITES = ("moveToXY", "setPreviousSpeed", "setRoute")


class _PoseReplay:
    """A driver that costs nothing: it hands the World, step by step, the poses a recorded drive's drivers
    returned (the ego was attached by that drive's driver; SUMO's control of it is already off)."""

    def __init__(self, poses: list) -> None:
        self._poses = iter(poses)

    def attach(self, world: World, vid: str) -> None:  # (an ego departing in the replay, as in the drive)
        world.take_control(vid)

    def control(self, world: World, vid: str):
        return next(self._poses)


def _replays(world: World, egos: list[str], steps: int) -> tuple[float, float]:
    """The override floor and the World without its drivers' cost [steps/s], from the World's rule-policy drive
    of `steps` steps run again (untimed) with its SUMO writes and its drivers' poses recorded:

    - the floor: those SUMO writes replayed from the same start (the same seed and departures: SUMO is
      deterministic), each step's writes then `simulationStep`, nothing else -- what SUMO itself costs per step
      with the egos overridden, whatever Python drives them;
    - the World alone: `World.step` from the same start with drivers that return the recorded poses -- all but
      the drivers (SUMO, the World's reads, placements and collision checks), what the stack costs with a
      driver that costs nothing.

    Both are checked to reproduce the drive (every vehicle's final position), else they would time another
    drive than the World's."""
    tv = world.traci.vehicle
    originals = {name: getattr(tv, name) for name in _OVERRIDE_WRITES}
    calls: list[list[tuple[Any, tuple]]] = []
    poses: dict[str, list] = {vid: [] for vid in egos}

    def recording(fn):
        def call(*args):
            calls[-1].append((fn, args))
            return fn(*args)
        return call

    def restart() -> None:
        world.drivers.update({vid: PlannerDriver(policy=RulePolicy()) for vid in egos})
        world.reset_until_departed()

    restart()
    drivers = dict(world.drivers)
    for vid, d in drivers.items():
        def control(w, v, _fn=d.control, _out=poses[vid]):
            pose = _fn(w, v)
            _out.append(pose)
            return pose
        d.control = control  # type: ignore[method-assign]
    for name, fn in originals.items():
        setattr(tv, name, recording(fn))
    try:
        for _ in range(steps):
            calls.append([])
            world.step()
    finally:
        for name, fn in originals.items():
            setattr(tv, name, fn)
    driven = {vid: tv.getPosition(vid) for vid in tv.getIDList()}

    def check(what: str) -> None:
        replayed = {vid: tv.getPosition(vid) for vid in tv.getIDList()}
        if replayed != driven:
            raise RuntimeError(f"bench env: {what} did not reproduce the drive ({driven} driven, {replayed} "
                               "replayed)")

    restart()
    sumo_step = world.session.traci.simulationStep
    t0 = time.perf_counter()
    for writes in calls:
        for fn, args in writes:
            fn(*args)
        sumo_step()
    floor = steps / (time.perf_counter() - t0)
    check("the replayed SUMO writes")

    restart()  # (the World calls each driver in the steps its ego is present: the same steps as recorded)
    world.drivers.update({vid: _PoseReplay(p) for vid, p in poses.items()})  # type: ignore[misc]
    t0 = time.perf_counter()
    for _ in range(steps):
        world.step()
    world_only = steps / (time.perf_counter() - t0)
    check("the World with the recorded poses")
    return floor, world_only


def _env_run(scenario: Scenario, steps: int) -> tuple[float, dict[str, Any]]:
    """Sim steps/s of the rule-policy drive through `TPRLParallelEnv` (variant `no-skip`) and its split."""
    from tprl_sumo.envs.controllers import BaselineController
    from tprl_sumo.envs.core import EnvConfig, TPRLParallelEnv

    env = TPRLParallelEnv(scenario, EnvConfig(variant=ENV_VARIANT))
    rule = BaselineController("rule")  # the `rule` baseline of `tprl evaluate`
    timers = {"world": 0.0, "rules": 0.0, "policy": 0.0}
    lane_changes = collisions = 0

    def start() -> World:
        """(Re)start the episode, untimed: reset, then stay until every vehicle has departed."""
        env.reset()
        world = env.world
        assert world is not None and env.rule_book is not None
        while not all(s.present for s in world.states.values()):
            env.step({a: 0 for a in env.agents})
        if isinstance(world.step, _Timed):  # the env reuses its World across episodes
            world.step.total = 0.0
        else:
            world.step = _Timed(world.step)  # type: ignore[method-assign]
        env.rule_book.step = _Timed(env.rule_book.step)  # type: ignore[method-assign]
        return world

    def collect(world: World) -> None:
        """Move the episode's timers and counts into the totals (the rule book is rebuilt on reset)."""
        nonlocal lane_changes, collisions
        timers["world"] += world.step.total  # type: ignore[attr-defined]
        world.step.total = 0.0  # type: ignore[attr-defined]
        timers["rules"] += env.rule_book.step.total  # type: ignore[union-attr]
        lane_changes += sum(env.driver(a).lane_changes_completed for a in env.possible_agents)
        collisions += len(world.collisions)

    sumo_step = None
    wall = 0.0
    n_sim = 0
    try:
        world = start()
        sumo_step = _Timed(world.session.traci.simulationStep)
        world.session.traci.simulationStep = sumo_step  # type: ignore[assignment]
        pc = time.perf_counter
        while n_sim < steps:
            sim0 = world.session.step_count
            t0 = pc()
            while env.agents and n_sim + world.session.step_count - sim0 < steps:
                tp = pc()
                actions = {a: rule.act(env, a, None) for a in env.agents}
                timers["policy"] += pc() - tp
                env.step(actions)
            wall += pc() - t0
            n_sim += world.session.step_count - sim0
            collect(world)
            if n_sim < steps:  # the episode ended first: a new one, untimed
                sumo_s = sumo_step.total
                world.session.traci.simulationStep = sumo_step.fn  # type: ignore[assignment]
                world = start()
                sumo_step = _Timed(world.session.traci.simulationStep)
                sumo_step.total = sumo_s
                world.session.traci.simulationStep = sumo_step  # type: ignore[assignment]
    finally:
        if sumo_step is not None and env.world is not None:
            env.world.session.traci.simulationStep = sumo_step.fn  # type: ignore[assignment]
        env.close()
    sumo_s = sumo_step.total if sumo_step is not None else 0.0
    parts = {
        "sumo_step_us": sumo_s / n_sim * 1e6,
        "world_us": timers["world"] / n_sim * 1e6,
        "rules_us": timers["rules"] / n_sim * 1e6,
        "policy_us": timers["policy"] / n_sim * 1e6,
        "env_rest_us": (wall - timers["world"] - timers["rules"] - timers["policy"]) / n_sim * 1e6,
        "lane_changes": lane_changes,
        "collisions": collisions,
    }
    return n_sim / wall, parts


def _rss_mb() -> tuple[float, float]:
    """Resident set size of this process now and at its peak [MB] (SUMO runs in-process with libsumo)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = float(line.split()[1]) / 1024.0
                    return rss, max(peak, rss)
    except OSError:
        pass
    return peak, peak


def bench_env(scenario: Scenario, steps: int = 20000, repeats: int = 3) -> dict[str, Any]:
    """Full stack steps/s vs bare SUMO, both as the World drives it and through the env, in the same run.

    Each repeat: bare SUMO `steps` steps, the World's full stack `steps` steps, then the env's rule-policy drive
    `steps` simulation steps (see the module docstring); medians over `repeats`. `rss_mb` is the process's
    resident set size after the run (`peak_rss_mb` its maximum).
    """
    if steps < 1 or repeats < 1:
        raise ValueError(f"steps and repeats must be >= 1 (got {steps}, {repeats})")
    full, bare, parts, env, env_parts = [], [], [], [], []
    for _ in range(repeats):
        b, f, p = _world_run(scenario, steps)
        bare.append(b)
        full.append(f)
        parts.append(p)
        e, ep = _env_run(scenario, steps)
        env.append(e)
        env_parts.append(ep)
    f, b, e = statistics.median(full), statistics.median(bare), statistics.median(env)
    med = {k: round(statistics.median(p[k] for p in parts), 2) for k in parts[0]}
    env_med = {k: round(statistics.median(p[k] for p in env_parts), 2) for k in env_parts[0]}
    rss, peak = _rss_mb()
    return {
        "scenario": scenario.name,
        "steps": steps,
        "repeats": repeats,
        "sim_steps_per_s": round(f, 1),
        "bare_sumo_steps_per_s": round(b, 1),
        "ratio": round(f / b, 4),
        "override_floor_steps_per_s": round(1e6 / med["override_floor_us"], 1),
        "ratio_to_floor": round(f * med["override_floor_us"] / 1e6, 4),
        "world_only_steps_per_s": round(1e6 / med["world_only_us"], 1),
        "world_only_ratio": round(1e6 / med["world_only_us"] / b, 4),
        "per_step_us": round(1e6 / f, 2),
        "breakdown_us_per_step": med,
        "full_runs": [round(x, 1) for x in full],
        "bare_runs": [round(x, 1) for x in bare],
        "env_variant": ENV_VARIANT,
        "env_sim_steps_per_s": round(e, 1),
        "env_ratio": round(e / b, 4),
        "env_per_step_us": round(1e6 / e, 2),
        "env_breakdown_us_per_step": env_med,
        "env_runs": [round(x, 1) for x in env],
        "rss_mb": round(rss, 1),
        "peak_rss_mb": round(peak, 1),
    }
