"""The libsumo world on real SUMO: Frenet vs SUMO's lane coordinates, override reactions, determinism, CLI runs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tprl_sumo import scenario
from tprl_sumo.cli import main
from tprl_sumo.errors import SimulationError
from tprl_sumo.sim.drivers import LaneKeepOverride
from tprl_sumo.sim.observation import paper_observation
from tprl_sumo.sim.recording import read_steps
from tprl_sumo.sim.route import read_net
from tprl_sumo.sim.scenario_run import run_scenario
from tprl_sumo.sim.session import SumoSession
from tprl_sumo.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
OVAL = ROOT / "scenarios" / "oval_train.toml"
CROSS = ROOT / "scenarios" / "crossroad_test.toml"


@pytest.mark.parametrize("path", [OVAL, CROSS], ids=["oval", "crossroad"])
def test_frenet_matches_sumo_lane_coordinates(path: Path) -> None:
    """On lane 0, our s equals SUMO's lane position mapped to geometry, and our d equals its lateral position."""
    sc = scenario.load(path)
    net = read_net(str(sc.net_file))
    with World(sc) as world:
        world.reset()
        tv = world.traci.vehicle
        checked = 0
        for k in range(6000):
            world.step()
            if k % 50:
                continue
            st = world.states["target"]
            if not st.present or st.lane_id.startswith(":"):
                continue
            lane = net.getLane(st.lane_id)
            if lane.getIndex() != 0:
                continue
            chain = st.geometry.chains[0]
            shape_len = float(np.sum(np.linalg.norm(np.diff(np.asarray(lane.getShape()), axis=0), axis=1)))
            factor = shape_len / lane.getLength()
            pos = tv.getLanePosition("target")  # front bumper [SUMO length units of this lane]
            half = 0.5 * st.spec.length
            if not half * factor <= pos <= lane.getLength():
                continue  # the centre is still on the previous lane
            # geometric start of this lane in the chain + SUMO's lane position scaled to geometry
            idx = [i for i, lid in enumerate(chain.lane_ids) if lid == st.lane_id]
            cand = []
            for i in idx:
                geo = float(np.sum([_geo_len(net, lid) for lid in chain.lane_ids[:i]]))
                cand.append(geo + pos * factor - half)  # centre = front - half length, geometric
            err_s = min(abs(st.geometry.frame.signed_gap(c, st.s)) for c in cand)
            assert err_s < 0.02, (st.lane_id, st.s, cand)
            # 2 cm: on a curve the centre of the rigid body lies inside the lane arc by about L^2/(8R)
            assert abs(st.d - tv.getLateralLanePosition("target")) < 0.02
            checked += 1
        assert checked >= 20


def _geo_len(net, lane_id: str) -> float:
    shape = np.asarray(net.getLane(lane_id).getShape())
    return float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))


def test_lateral_offset_of_overridden_ego_is_seen_by_sumo() -> None:
    """moveToXY keeps our exact lateral offset: SUMO reports it as the lateral lane position."""

    class Offset(LaneKeepOverride):
        def attach(self, world, vid):
            super().attach(world, vid)
            self._d[vid] = 0.1

    sc = scenario.load(OVAL)
    with World(sc, {"ego": Offset(speed=0.3)}) as world:
        world.reset()
        for _ in range(800):
            world.step()
        st = world.states["ego"]
        assert abs(world.traci.vehicle.getLateralLanePosition("ego") - 0.1) < 2e-3
        assert abs(st.d - 0.1) < 2e-3


def test_overridden_crawling_ego_makes_sumo_follower_brake() -> None:
    """An ego crawling at 0.1 m/s ahead: the SUMO target behind it slows to the ego's speed, no collision."""
    sc = scenario.load(OVAL)
    ego = replace(sc.vehicle("ego"), depart_time=0.0, depart_speed=0.1, depart_pos=3.0)
    target = replace(sc.vehicle("target"), depart_time=2.0, depart_speed=0.556, desired_speed=0.556)
    sc = replace(sc, vehicles=(ego, target))
    with World(sc, {"ego": LaneKeepOverride(speed=0.1)}) as world:
        world.reset()
        speeds = []
        for _ in range(int(40 / sc.step_length)):
            world.step()
            if world.states["target"].present:
                speeds.append(world.states["target"].speed)
        gap = world.states["target"].geometry.frame.signed_gap(world.states["target"].s, world.states["ego"].s)
        assert max(speeds) > 0.5, "the follower first drives at its own speed"
        assert speeds[-1] < 0.12, f"the follower must brake to the crawling ego's speed, got {speeds[-1]:.3f} m/s"
        assert 0.5 < gap < 2.0
        assert world.collisions == []


def test_second_simulation_in_one_process_is_refused() -> None:
    sc = scenario.load(OVAL)
    a = SumoSession(sc)
    a.start()
    try:
        with pytest.raises(SimulationError, match="already open"):
            SumoSession(sc).start()
    finally:
        a.close()
    b = SumoSession(sc)  # closing releases the process's simulation
    b.start()
    b.close()


def test_session_closed_on_exception() -> None:
    sc = scenario.load(OVAL)
    with pytest.raises(RuntimeError, match="boom"):
        with World(sc) as world:
            world.reset()
            raise RuntimeError("boom")
    with World(sc) as world:  # a new one opens: the failed one was closed
        world.reset()


def test_same_seed_same_trajectory(tmp_path: Path) -> None:
    sc = scenario.load(OVAL)
    for name in ("a", "b"):
        run_scenario(sc, lambda vid: LaneKeepOverride(), duration=40.0, record_dir=tmp_path / name, progress=False)
    a = (tmp_path / "a" / "steps.csv").read_text()
    b = (tmp_path / "b" / "steps.csv").read_text()
    assert len(a.splitlines()) > 2000
    assert a == b
    rows = read_steps(tmp_path / "a" / "steps.csv")
    assert {r["id"] for r in rows} == {"target", "ego"}
    assert (tmp_path / "a" / "fcd.xml").stat().st_size > 0
    meta = json.loads((tmp_path / "a" / "meta.json").read_text())
    assert meta["seed"] == sc.seed and meta["sim_steps"] == 2000


def test_paper_observation_units() -> None:
    sc = scenario.load(OVAL)
    with World(sc, {"ego": LaneKeepOverride(speed=0.556)}) as world:
        world.reset()
        while not world.states["ego"].present:
            world.step()
        world.step()
        r_s, r_d, d_l, d_r, v = paper_observation(world, "ego")
        # target departed 8 s earlier at 0.278 m/s from the same place: about 2.2 m ahead, same lane
        assert 1.8 < r_s < 2.6 and abs(r_d) < 1e-3
        assert abs(d_l - 0.25) < 0.01 and abs(d_r - 0.25) < 0.01
        assert abs(v - 0.556) < 0.05


def test_cli_run_sumo_driver_finishes_five_laps(capsys) -> None:
    assert main(["scenario", "run", str(OVAL), "--ego-driver", "sumo", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["vehicles"]["ego"]["laps"] == 5
    assert out["collisions"] == 0 and out["teleports"] == 0 and out["episode_complete"]


def test_cli_record_refuses_non_empty_dir(tmp_path: Path, capsys) -> None:
    (tmp_path / "keep.txt").write_text("a previous run")
    assert main(["scenario", "run", str(OVAL), "--duration", "1", "--record", str(tmp_path)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "a previous run"


def test_cli_bench_sim_json(capsys) -> None:
    assert main(["bench", "sim", "--steps", "500", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["bare_sumo_steps_per_s"] > 0 and out["world_steps_per_s"] > 0


def test_overridden_ego_rear_ending_the_target_is_a_collision() -> None:
    """A lane-keeping override at 0.556 m/s that ignores the slow target ahead hits it: counted once."""
    sc = scenario.load(OVAL)
    with World(sc, {"ego": LaneKeepOverride(speed=0.556)}) as world:
        world.reset()
        for _ in range(int(30 / sc.step_length)):
            world.step()
        assert [(c.a, c.b) for c in world.collisions] == [("ego", "target")]
        assert world.unconfirmed == []


def test_ego_in_lane_1_through_a_junction_is_on_sumo_lanes_beside_a_target() -> None:
    """The ego overrides lane 1 through junction N while the SUMO target goes straight on in lane 0 (0.26 m
    apart). SUMO has the ego on lane 1's junction lanes (our lane as moveToXY's hint) and reports nothing. With
    keepRoute=3's route matching (before issue 13) it could not map the ego there, checked it at the end of
    ring_WN_1 and reported a junction collision the footprints contradicted (World.unconfirmed)."""
    base = scenario.load(CROSS)
    tgt = replace(base.vehicle("target"), route=("ring_WN", "ring_NE", "ring_ES"), loop=False, depart_time=0.0,
                  depart_pos=0.0, lane=0)
    ego = replace(base.vehicle("ego"), route=("ring_WN", "N_in", "W_out"), loop=False, depart_time=10.0,
                  depart_pos=0.0, lane=1, depart_speed=0.556, desired_speed=0.556)
    sc = replace(base, vehicles=(tgt, ego), episode=replace(base.episode, ego_laps=None, max_time=40.0))
    with World(sc, {"ego": LaneKeepOverride(speed=0.556)}) as world:
        world.reset()
        lanes = []
        while world.time < 22.0:
            world.step()
            st = world.states["ego"]
            if st.present and (not lanes or lanes[-1] != st.lane_id):
                lanes.append(st.lane_id)
        assert lanes == ["ring_WN_1", ":N_4_0", ":N_6_0"]
        assert world.states["ego"].sumo_offnet_steps == 0 and world.states["ego"].sumo_wrong_lane_steps == 0
        assert world.collisions == [] and world.unconfirmed == []


FOLLOW_THROUGH_JUNCTION = """
name = "follow_through_junction"
net = "crossroad"
step_length = 0.02
seed = 1

[episode]
max_time = 60.0

[[vehicles]]
id = "ego"
role = "ego"
route = ["ring_WN", "N_in", "W_out"]   # a right turn at N: lane 1 takes two junction lanes, :N_4_0 and :N_6_0
loop = false
depart_time = 0.0
depart_speed = 0.2
desired_speed = 0.2
lane = 1

[[vehicles]]
id = "follower"
role = "target"
route = ["ring_WN", "N_in", "W_out"]
loop = false
depart_time = 18.0       # catches up (0.556 vs 0.2 m/s) while the ego is in the junction
depart_speed = 0.556
desired_speed = 0.556
lane = 1
"""


def test_faster_sumo_follower_slows_behind_the_ego_in_lane_1_through_a_junction(tmp_path: Path) -> None:
    """A SUMO vehicle at 0.556 m/s behind an overridden ego crawling at 0.2 m/s in lane 1 through junction N:
    SUMO has the ego on the junction's lane-1 lanes every step, so the follower brakes for it there and stays
    behind, with no collision (SUMO's nor ours). Before issue 13 SUMO had the ego off its network on those
    lanes and the follower drove through it (a footprint collision at 28.2 s)."""
    path = tmp_path / "follow.toml"
    path.write_text(FOLLOW_THROUGH_JUNCTION)
    sc = scenario.load(path)
    with World(sc, {"ego": LaneKeepOverride(speed=0.2)}) as world:
        world.reset()
        ego, fol = world.states["ego"], world.states["follower"]
        free, in_junction, gaps, lanes = [], [], [], set()
        while world.time < 45.0:
            world.step()
            if ego.present:
                lanes.add(ego.lane_id)
            if ego.present and fol.present:
                gaps.append(fol.geometry.frame.signed_gap(fol.s, ego.s))
                (in_junction if ego.lane_id.startswith(":") else free).append(fol.speed)
        assert {":N_4_0", ":N_6_0"} <= lanes, "the ego drives lane 1 through junction N"
        assert ego.sumo_offnet_steps == 0 and ego.sumo_wrong_lane_steps == 0
        assert max(free) > 0.5, "the follower first drives at its own speed"
        assert min(in_junction) < 0.25, f"the follower must slow behind the ego, got {min(in_junction):.3f} m/s"
        assert min(gaps) > 0.5 * (ego.spec.length + fol.spec.length), "the follower stays behind the ego"
        assert world.collisions == [] and world.unconfirmed == []


@pytest.mark.parametrize("path", [OVAL, CROSS], ids=["oval", "crossroad"])
def test_sumo_lane_of_a_route_position_contains_it(path: Path) -> None:
    """Every point of every route lane's centre maps (RouteGeometry.sumo_lane) to a SUMO lane of that lane index
    whose shape passes within a quarter lane width of it, through every junction lane of the lap; `inside` puts
    a point just before a lane's start or past its end between the perpendiculars at its ends."""
    from sumolib import geomhelper

    sc = scenario.load(path)
    net = read_net(str(sc.net_file))
    g = world_geometry(sc)
    seen = set()
    for k in range(g.n_lanes):
        for s in np.arange(0.0, g.length, 0.01):
            x, y, _ = g.frame.pose_at(float(s), g.lane_centre_d(k))
            lane = g.sumo_lane(float(s), k)
            sumo = net.getLane(lane.lane_id)
            assert (lane.edge_id, lane.index) == (sumo.getEdge().getID(), sumo.getIndex())
            before = sumo
            while before.getEdge().getFunction() == "internal":
                before = before.getIncoming()[0]
            assert g.edges[lane.route_pos] == before.getEdge().getID()  # the edge it is on or leaves
            assert geomhelper.distancePointToPolygon((x, y), sumo.getShape()) < 0.25 * g.lane_width, (s, k, lane)
            seen.add(lane.lane_id)
    assert seen == {lid for ch in g.chains for lid in ch.lane_ids}
    lane = g.chains[-1].sumo_lanes[1]
    ax, ay, ux, uy = lane.first
    bx, by, vx, vy = lane.last
    for (x, y) in ((ax - 0.01 * ux - 0.05 * uy, ay - 0.01 * uy + 0.05 * ux), (bx + 0.01 * vx, by + 0.01 * vy)):
        mx, my = lane.inside(x, y)
        assert (mx - ax) * ux + (my - ay) * uy > 0 and (mx - bx) * vx + (my - by) * vy < 0
        assert 0.01 < np.hypot(mx - x, my - y) < 0.0102
    assert lane.inside(0.5 * (ax + bx), 0.5 * (ay + by)) == (0.5 * (ax + bx), 0.5 * (ay + by))


def world_geometry(sc):
    """The route geometry of the scenario's first ego."""
    from tprl_sumo.sim.route import route_geometry

    ego = sc.egos[0]
    return route_geometry(str(sc.net_file), ego.route, ego.loop)
