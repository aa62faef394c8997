"""The ego driver in SUMO: command/refusal semantics, tracking bounds, emergency brake, rule policy episodes."""

from __future__ import annotations

import gc
import weakref
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tprl_sumo import scenario
from tprl_sumo.planning import driver as driver_mod
from tprl_sumo.planning.driver import PlannerDriver, corridor_for
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.planning.safety import EmergencyBrake, Neighbour
from tprl_sumo.sim.route import RouteGeometry
from tprl_sumo.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
OVAL = ROOT / "scenarios" / "oval_train.toml"
CROSS = ROOT / "scenarios" / "crossroad_test.toml"


def _run_until(world: World, t: float) -> None:
    while world.time < t - 1e-9:
        world.step()


def _alone(sc: scenario.Scenario) -> scenario.Scenario:
    """The scenario without its target (an empty road for the ego)."""
    return replace(sc, vehicles=tuple(v for v in sc.vehicles if v.is_ego))


def test_corridor_cache_is_keyed_by_the_geometry_object() -> None:
    """Each geometry gets its own corridor, and a collected geometry leaves no entry behind (an id-keyed cache
    kept it, and could hand that stale corridor to a later geometry that happened to reuse the id)."""
    sc = scenario.load(OVAL)
    v = sc.vehicles[0]
    g1 = RouteGeometry(str(sc.net_file), v.route, v.loop)
    g2 = RouteGeometry(str(sc.net_file), v.route, v.loop)
    assert weakref.ref(g1)() is g1  # RouteGeometry is weak-referenceable
    c1, c2 = corridor_for(g1), corridor_for(g2)
    assert corridor_for(g1) is c1 and c2 is not c1
    assert c1.frame is g1.frame and c2.frame is g2.frame
    n = len(driver_mod._CORRIDORS)
    del g1, c1
    gc.collect()
    assert len(driver_mod._CORRIDORS) == n - 1
    assert corridor_for(g2) is c2


def test_commands_and_refusals_on_empty_oval() -> None:
    sc = _alone(scenario.load(OVAL))
    drv = PlannerDriver()
    with World(sc, {"ego": drv}) as world:
        world.reset()
        _run_until(world, 12.0)
        assert drv.command(0).accepted and drv.command(0).reason == "stay"
        assert drv.command(2) == type(drv.command(0))(False, "no lane on that side")  # lane 0 is the rightmost
        res = drv.command(1)
        assert res.accepted, res
        assert drv.executing
        again = drv.command(1)
        assert not again.accepted and again.reason == "trajectory executing"
        assert drv.command(2).reason == "trajectory executing"
        t_cmd = world.time
        while drv.executing and world.time < t_cmd + 20:
            world.step()
        assert not drv.executing, "the lane change completes"
        assert drv.lane == 1 and world.states["ego"].lane == 1
        assert abs(world.states["ego"].d - 0.5) < 0.06
        assert [e.kind for e in drv.events] == ["command_refused", "command_accepted", "command_refused",
                                                "command_refused", "lane_change_completed"]
        assert drv.command(1).reason == "no lane on that side"
        with pytest.raises(ValueError, match="0 \\(stay\\), 1 \\(left\\) or 2 \\(right\\)"):
            drv.command(3)


def test_unsafe_when_a_vehicle_is_alongside() -> None:
    """A target driving alongside in the left lane: changing left is refused as unsafe."""
    sc = scenario.load(OVAL)
    target = replace(sc.vehicle("target"), lane=1, depart_time=8.0, depart_speed=0.556, desired_speed=0.556)
    sc = replace(sc, vehicles=(target, sc.vehicle("ego")))
    drv = PlannerDriver()
    with World(sc, {"ego": drv}) as world:
        world.reset()
        _run_until(world, 9.0)
        res = drv.command(1)
        assert not res.accepted and res.reason == "unsafe"
        assert drv.refusals == {"unsafe": 1}


def test_lane_change_tracking_bounds_straight_and_curve() -> None:
    """Lateral deviation from the planned trajectory stays small on the straight and through the curve."""
    sc = _alone(scenario.load(OVAL))
    for t_cmd, name in ((9.0, "straight"), (26.0, "curve")):
        drv = PlannerDriver()
        with World(sc, {"ego": drv}) as world:
            world.reset()
            _run_until(world, t_cmd)
            assert drv.command(1).accepted
            traj = drv.trajectory
            errs = []
            while drv.executing:
                world.step()
                x, y = drv.state[0], drv.state[1]
                ref = traj.sample(world.time)
                errs.append(float(np.hypot(x - ref[0], y - ref[1])))
            assert max(errs) < 0.05, (name, max(errs))  # 5 cm against a 0.5 m lane
            assert float(np.sqrt(np.mean(np.square(errs)))) < 0.02, name


def test_keeping_lane_follows_slow_leader_at_its_speed() -> None:
    sc = scenario.load(OVAL)
    drv = PlannerDriver()
    with World(sc, {"ego": drv}) as world:
        world.reset()
        _run_until(world, 60.0)
        ego, tgt = world.states["ego"], world.states["target"]
        gap = ego.geometry.frame.signed_gap(ego.s, tgt.s) - 0.5
        assert abs(ego.speed - tgt.speed) < 0.05
        assert 0.1 < gap < 0.8
        assert drv.brake.activations == 0 and world.collisions == []


def test_emergency_brake_counts_rising_edges() -> None:
    eb = EmergencyBrake()
    close = [Neighbour("t", 0.55, 0.0, 0.0, 0.5, 0.25)]  # bumper gap 0.05 m, standing
    far = [Neighbour("t", 5.0, 0.0, 0.3, 0.5, 0.25)]
    other_lane = [Neighbour("t", 0.55, 0.5, 0.0, 0.5, 0.25)]
    assert eb.threat(0.3, 2.0, 0.5, 0.25, 0.0, 0.0, far, 0.02) == ""
    assert eb.threat(0.3, 2.0, 0.5, 0.25, 0.0, 0.0, other_lane, 0.02) == ""
    assert eb.threat(0.3, 2.0, 0.5, 0.25, 0.0, 0.5, other_lane, 0.02) != ""  # its corridor reaches lane 1
    for _ in range(3):
        assert eb.update(1.0, eb.threat(0.3, 2.0, 0.5, 0.25, 0.0, 0.0, close, 0.02))
    assert eb.activations == 1
    for _ in range(eb.config.release_steps):
        eb.update(2.0, "")
    assert not eb.active
    eb.update(3.0, "gap")
    assert eb.activations == 2 and eb.activation_times == [1.0, 3.0]


def test_emergency_brake_fires_and_prevents_collision() -> None:
    """A target standing still in the ego's lane: the ego stops behind it, the brake counts the activation."""
    sc = scenario.load(OVAL)
    target = replace(sc.vehicle("target"), depart_pos=4.0, depart_speed=0.0, desired_speed=0.01)
    sc = replace(sc, vehicles=(target, replace(sc.vehicle("ego"), depart_time=0.5)))
    drv = PlannerDriver()
    # lane keeping that ignores the leader, so only the brake can save it
    drv._leader = lambda others, lane: None  # type: ignore[method-assign]
    with World(sc, {"ego": drv}) as world:
        world.reset()
        _run_until(world, 20.0)
        assert world.collisions == []
        assert drv.brake.activations >= 1
        assert world.states["ego"].speed < 0.05


def _episode(path: Path, seed: int, duration: float) -> tuple[int, dict]:
    """One rule-policy episode with random initial gap and speeds; returns (collisions, driver stats)."""
    rng = np.random.default_rng(seed)
    sc = scenario.load(path)
    tgt_speed = float(rng.uniform(0.15, 0.35))
    ego_speed = float(rng.uniform(0.45, 0.6))
    target = replace(sc.vehicle("target"), depart_speed=tgt_speed, desired_speed=tgt_speed,
                     depart_pos=float(rng.uniform(0.0, 1.5)))
    ego = replace(sc.vehicle("ego"), depart_time=float(rng.uniform(4.0, 12.0)), depart_speed=min(ego_speed, 0.3),
                  desired_speed=ego_speed)
    sc = replace(sc, vehicles=(target, ego), seed=seed)
    drv = PlannerDriver(policy=RulePolicy())
    with World(sc, {"ego": drv}) as world:
        world.reset()
        _run_until(world, duration)
        return len(world.collisions), drv.stats()


@pytest.mark.parametrize("path", [OVAL, CROSS], ids=["oval", "crossroad"])
@pytest.mark.parametrize("seed", [1, 2])
def test_rule_policy_random_episodes_no_collision(path: Path, seed: int) -> None:
    collisions, stats = _episode(path, seed, 90.0)
    assert collisions == 0, stats
    assert stats["lane_changes_completed"] >= 1, stats


@pytest.mark.slow
def test_rule_policy_200_episodes_no_collision() -> None:
    """200 seeded episodes (100 per map), random initial gaps and speeds: zero collisions."""
    total, changes = 0, 0
    for seed in range(100):
        for path in (OVAL, CROSS):
            c, stats = _episode(path, 1000 + seed, 60.0)
            total += c
            changes += stats["lane_changes_completed"]
    assert total == 0
    assert changes > 100


def _line(start, velocity, times):
    """Covering circles (3 per car, 0.5 m x 0.25 m) of a car moving straight: (K, 3, 2)."""
    import numpy as np

    start, velocity = np.asarray(start, float), np.asarray(velocity, float)
    heading = velocity / np.linalg.norm(velocity)
    lon = np.array([-1 / 3, 0.0, 1 / 3]) * 0.5
    centres = start + velocity * times[:, None]
    return centres[:, None, :] + lon[None, :, None] * heading[None, None, :]


def test_emergency_brake_predicts_crossing_traffic() -> None:
    """Footprint prediction: a car crossing the ego's path soon triggers; later, or in a parallel lane, not."""
    import numpy as np

    eb = EmergencyBrake()
    times = 0.1 * np.arange(1, 21)
    r = float(np.hypot(0.5 / 6, 0.125))
    ego = _line((0.0, 0.0), (0.5, 0.0), times)  # eastbound at 0.5 m/s; stopping time 0.25 s + slack 0.5 s
    soon = _line((0.35, -0.6), (0.0, 1.0), times)  # crosses the ego's path at x = 0.35 m in ~0.6 s
    late = _line((1.0, -2.0), (0.0, 1.0), times)  # reaches the ego's path after ~1.9 s
    parallel = _line((0.0, 0.5), (0.5, 0.0), times)  # the lane beside, same speed
    assert "predicted overlap with x" in eb.overlap_threat(ego, soon, r, r, times, 0.5, 2.0, "x")
    assert eb.overlap_threat(ego, late, r, r, times, 0.5, 2.0, "x") == ""
    assert eb.overlap_threat(ego, parallel, r, r, times, 0.5, 2.0, "x") == ""


@pytest.mark.slow
def test_a_target_waiting_at_the_crossing_does_not_stop_the_ego_for_good() -> None:
    """Crossroad soak (seed 0) episode 141: the target waits at the figure-8 crossing for the ego to pass. The
    driver took the target's lateral offset in the target's own route frame (0: centred in its lane) for one in
    the ego's, saw it 'in its lane' 0.24 m ahead and braked (gap -0.23 m); both stood still for the rest of the
    hour. In the ego's frame the target is 0.97 m to the side: the ego goes on and completes its lap."""
    from tprl_sumo.randomize import draw_episode

    sc, _ = draw_episode(scenario.load(CROSS), 0, 141)
    drivers = {v.id: PlannerDriver(policy=RulePolicy()) for v in sc.egos}
    with World(sc, drivers) as world:
        world.reset(sc.seed)
        _run_until(world, 125.0)  # the stop came at 114 s, at s = 51.95 m
        ego = world.states["ego"]
        assert ego.speed > 0.1 and ego.s > 53.0, (ego.s, ego.speed, drivers["ego"].brake.reason)
        assert not world.collisions
        assert all("to target" not in e.detail for e in drivers["ego"].events if e.kind == "emergency_brake")


@pytest.mark.slow
def test_a_lane_change_slowed_by_the_brake_keeps_to_its_path() -> None:
    """highway_ring soak (seed 0) episode 489: the emergency brake took the ego from 28 to 5 m/s early in a lane
    change. Tracked on the plan's clock, the reference ran ~100 m ahead of the car, and the MPC cut across the
    inside of the curve: 154 steps off the road, 12 m at worst. With the plan re-timed to where the car is on
    its path, the ego stays on the road and completes the change later."""
    from tprl_sumo.envs.episode import off_road
    from tprl_sumo.randomize import draw_episode

    sc, _ = draw_episode(scenario.load("highway_ring"), 0, 489)
    drivers = {v.id: PlannerDriver(policy=RulePolicy()) for v in sc.egos}
    offroad = 0
    with World(sc, drivers) as world:
        world.reset(sc.seed)
        while world.time < 27.0:
            world.step()
            ego = world.states["ego"]
            offroad += ego.present and off_road(ego)
    events = [(e.kind, e.detail) for e in drivers["ego"].events]
    assert ("emergency_brake", "predicted overlap with car_2 in 1.7 s") in events  # the brake of the episode
    assert offroad == 0
    assert ("lane_change_completed", "lane 1") in events[events.index(("command_accepted", "right"), 3):]
