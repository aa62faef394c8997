"""Labels (atomic propositions): unit tests on constructed states of the real nets, and scripted real SUMO runs.

Real runs (no mocks): the ego is an override driver that follows a scripted lateral profile (a quintic d(s)
over `LC_LENGTH` metres of route) and the target is SUMO-driven. They check the issue's three cases:
an ego in the left lane of an empty road violates R1 at every step; a lane change into a gap shorter than the
safe distance violates R2; a clean overtake violates neither (and an early one violates R1 exactly while the
ego is in the left lane with nobody within dense_radius).
"""

from __future__ import annotations

import math
import subprocess
import types
from dataclasses import replace
from pathlib import Path

import pytest

from tprl_sumo import scenario
from tprl_sumo.geometry import quintic_step, quintic_step_slope
from tprl_sumo.nets import netconvert_binary
from tprl_sumo.rules import KNOWN_ATOMS
from tprl_sumo.rules.labels import Labeler, compute_labels, route_tables, safe_distance
from tprl_sumo.rules.reward import RuleBook
from tprl_sumo.scenario import LabelParams, VehicleSpec
from tprl_sumo.sim.drivers import LaneKeepOverride
from tprl_sumo.sim.route import route_geometry
from tprl_sumo.sim.world import BumperPose, VehicleState, World

ROOT = Path(__file__).resolve().parent.parent
OVAL = scenario.load(ROOT / "scenarios" / "oval_train.toml")
CROSS = scenario.load(ROOT / "scenarios" / "crossroad_test.toml")
LC_LENGTH = 3.0  # [m] of route for one scripted lane change (about 5.4 s at 0.556 m/s)


# ---------------------------------------------------------------------------------------------------------------
# constructed states on the real nets
# ---------------------------------------------------------------------------------------------------------------


def _place(sc, vid: str, s: float, d: float, v: float, dpsi: float = 0.0, route: tuple[str, ...] | None = None,
           spec: VehicleSpec | None = None) -> VehicleState:
    """A present vehicle with its centre at route position (s, d), heading = road heading + dpsi."""
    spec = spec or sc.vehicle(vid)
    g = route_geometry(str(sc.net_file), route or spec.route, spec.loop)
    st = VehicleState(id=vid, spec=spec, geometry=g, present=True)
    x, y, psi = g.frame.pose_at(s, d)
    st.x, st.y, st.psi, st.s, st.d, st.speed, st.lane = x, y, psi + dpsi, s, d, v, g.lane_index(d)
    return st


def _world(sc, *states: VehicleState):
    return types.SimpleNamespace(states={st.id: st for st in states}, scenario=sc)


def _labels(sc, *states: VehicleState, params: LabelParams | None = None, ego: str = "ego"):
    lb = Labeler(ego, params or sc.labels)
    out = lb.compute(_world(sc, *states))
    assert set(out) == KNOWN_ATOMS
    return out, lb.detail


def test_safe_distance_formula() -> None:
    # ego 0.556 m/s behind the 0.278 m/s target: 0.556*0.3 + 0.556^2/2 - 0.278^2/4 + 0.1
    assert safe_distance(0.556, 0.278, 0.3, 1.0, 2.0, 0.1) == pytest.approx(0.402047, abs=1e-6)
    assert safe_distance(0.278, 0.278, 0.3, 1.0, 2.0, 0.1) == pytest.approx(0.202721, abs=1e-6)
    assert safe_distance(0.278, 0.556, 0.3, 1.0, 2.0, 0.1) == pytest.approx(0.144758, abs=1e-6)
    assert safe_distance(0.278, 1.0, 0.3, 1.0, 2.0, 0.1) == pytest.approx(0.1)  # leader much faster: min gap
    assert safe_distance(0.0, 0.0, 0.3, 1.0, 2.0, 0.0) == 0.0


def test_empty_road_in_lane_zero() -> None:
    lab, det = _labels(OVAL, _place(OVAL, "ego", 3.0, 0.0, 0.556))
    assert lab == {
        "dense": False, "right": False, "left": False, "in_front": False, "behind": False, "sd_front": True,
        "sd_rear": True, "lane_change": False, "rightmost_lane": True,
        "speed_limit_ok": True, "braking_hard": False, "faster_than_left": False,
    }
    assert det.lanes == (0, 0) and det.half_length == pytest.approx(0.25) and det.half_width == pytest.approx(0.125)
    assert det.front_id is None and det.front_gap == math.inf


@pytest.mark.parametrize(("dist", "count", "dense"), [(1.49, 1, True), (1.51, 1, False), (1.0, 2, False)])
def test_dense_is_a_euclidean_centre_distance(dist: float, count: int, dense: bool) -> None:
    # the target in the other lane (0.5 m to the left): Euclidean distance sqrt(ds^2 + 0.5^2)
    ds = math.sqrt(dist * dist - 0.25)
    params = replace(OVAL.labels, dense_count=count)
    lab, det = _labels(OVAL, _place(OVAL, "ego", 3.0, 0.0, 0.5), _place(OVAL, "target", 3.0 + ds, 0.5, 0.3),
                       params=params)
    assert lab["dense"] is dense
    assert det.n_near == (1 if dist <= 1.5 else 0)


@pytest.mark.parametrize(
    ("d", "dpsi", "crossing"),
    [
        (0.124, 0.0, False),  # left edge at 0.249: still inside lane 0
        (0.126, 0.0, True),  # left edge at 0.251: over the boundary at d = 0.25
        (0.376, 0.0, False),  # right edge at 0.251: inside lane 1
        (0.10, 0.0, False),
        (0.10, 0.2, True),  # turned 0.2 rad: half width 0.25 sin 0.2 + 0.125 cos 0.2 = 0.172 > 0.15
    ],
)
def test_lane_change_is_a_footprint_over_a_lane_boundary(d: float, dpsi: float, crossing: bool) -> None:
    lab, det = _labels(OVAL, _place(OVAL, "ego", 3.0, d, 0.5, dpsi))
    assert lab["lane_change"] is crossing
    assert (det.lanes[1] > det.lanes[0]) is crossing


def test_lane_jump_between_steps_is_a_lane_change() -> None:
    """SUMO's own lane changes (no sublane model) jump a lane in one step: that step is a lane change."""
    lb = Labeler("ego", OVAL.labels)
    seq = [lb.compute(_world(OVAL, _place(OVAL, "ego", 3.0 + 0.01 * k, d, 0.5)))["lane_change"]
           for k, d in enumerate([0.0, 0.0, 0.5, 0.5])]
    assert seq == [False, False, True, False]
    lb.reset()  # a new episode has no previous lane
    assert lb.compute(_world(OVAL, _place(OVAL, "ego", 3.0, 0.5, 0.5)))["lane_change"] is False


def test_rightmost_lane_is_the_centre_lane() -> None:
    assert _labels(OVAL, _place(OVAL, "ego", 3.0, 0.24, 0.5))[0]["rightmost_lane"] is True  # centre in lane 0
    assert _labels(OVAL, _place(OVAL, "ego", 3.0, 0.26, 0.5))[0]["rightmost_lane"] is False  # centre in lane 1
    assert _labels(OVAL, _place(OVAL, "ego", 3.0, 0.5, 0.5))[0]["rightmost_lane"] is False


def test_relations_in_front_behind_left_right() -> None:
    ego0 = _place(OVAL, "ego", 3.0, 0.0, 0.5)
    cases = [
        (_place(OVAL, "target", 5.0, 0.0, 0.3), {"in_front"}),
        (_place(OVAL, "target", 1.0, 0.0, 0.3), {"behind"}),
        (_place(OVAL, "target", 3.2, 0.5, 0.3), {"left"}),  # alongside in lane 1
        (_place(OVAL, "target", 7.5, 0.5, 0.3), {"left"}),  # ahead in lane 1: left, not in front
        (_place(OVAL, "target", 8.1, 0.0, 0.3), set()),  # 5.1 m ahead: beyond relation_range (5 m)
    ]
    for other, expected in cases:
        lab, _ = _labels(OVAL, ego0, other)
        got = {k for k in ("in_front", "behind", "left", "right") if lab[k]}
        assert got == expected, (other.s, other.d, lab)
    lab, _ = _labels(OVAL, _place(OVAL, "ego", 3.0, 0.5, 0.5), _place(OVAL, "target", 3.0, 0.0, 0.3))
    assert lab["right"] and not (lab["left"] or lab["in_front"] or lab["behind"])
    # straddling the boundary, the ego shares both lanes: a vehicle ahead in lane 1 is in front, not left
    lab, _ = _labels(OVAL, _place(OVAL, "ego", 3.0, 0.25, 0.5), _place(OVAL, "target", 5.0, 0.5, 0.3))
    assert lab["in_front"] and not lab["left"]


@pytest.mark.parametrize(("gap", "safe"), [(0.39, False), (0.41, True)])
def test_sd_front_threshold_on_a_straight(gap: float, safe: bool) -> None:
    """0.556 m/s behind 0.278 m/s needs 0.402 m of bumper gap (both cars 0.5 m long: ds = gap + 0.5)."""
    lab, det = _labels(OVAL, _place(OVAL, "ego", 2.0, 0.0, 0.556), _place(OVAL, "target", 2.5 + gap, 0.0, 0.278))
    assert lab["sd_front"] is safe and lab["in_front"]
    assert det.front_id == "target"
    assert det.front_gap == pytest.approx(gap, abs=1e-9)
    assert det.front_required == pytest.approx(0.402047, abs=1e-6)


def test_sd_front_checks_every_lane_the_footprint_occupies() -> None:
    """Straddling lanes 0 and 1, a close vehicle ahead in lane 1 makes sd_front false (lane 0 is free)."""
    ego = _place(OVAL, "ego", 2.0, 0.2, 0.556)  # footprint d in [0.075, 0.325]: lanes 0 and 1
    close_left = _place(OVAL, "target", 2.8, 0.5, 0.278)  # bumper gap 0.3 in lane 1
    lab, det = _labels(OVAL, ego, close_left)
    assert lab["lane_change"] and not lab["sd_front"] and det.front_gap == pytest.approx(0.3, abs=1e-9)
    # the same vehicle with the ego back at its lane centre: it is left, not in front; sd_front is true
    lab, _ = _labels(OVAL, _place(OVAL, "ego", 2.0, 0.0, 0.556), close_left)
    assert lab["sd_front"] and lab["left"] and not lab["lane_change"]


def test_sd_rear_uses_the_follower_speed() -> None:
    """A 0.556 m/s vehicle 0.3 m behind a 0.278 m/s ego: it needs 0.402 m, so sd_rear is false."""
    lab, det = _labels(OVAL, _place(OVAL, "ego", 3.0, 0.0, 0.278), _place(OVAL, "target", 2.2, 0.0, 0.556))
    assert lab["behind"] and not lab["sd_rear"] and lab["sd_front"]
    assert det.rear_gap == pytest.approx(0.3, abs=1e-9) and det.rear_required == pytest.approx(0.402047, abs=1e-6)


def test_gap_along_the_inner_lane_of_a_curve() -> None:
    """On the east semicircle (reference = lane 0, radius 2.75) lane 1 (radius 2.25) is shorter: the gap along
    it is ds - 0.5 * (heading change), i.e. ds * 2.25 / 2.75, not ds."""
    tab = route_tables(route_geometry(str(OVAL.net_file), OVAL.vehicle("ego").route, True), str(OVAL.net_file))
    s0 = tab.edge_start[1] + 2.0  # well inside the 'east' edge
    ds = 1.2
    lab, det = _labels(OVAL, _place(OVAL, "ego", s0, 0.5, 0.3), _place(OVAL, "target", s0 + ds, 0.5, 0.3))
    arc = ds * 2.25 / 2.75
    assert det.front_gap == pytest.approx(arc - 0.5, abs=0.01)
    # the chord between the centres is almost that arc (the cars are 0.98 m apart around a 2.25 m radius)
    chord = 2 * 2.25 * math.sin(0.5 * ds / 2.75)
    assert abs(chord - arc) < 0.01


def test_road_heading_is_continuous_and_exact_on_the_oval() -> None:
    tab = route_tables(route_geometry(str(OVAL.net_file), OVAL.vehicle("ego").route, True), str(OVAL.net_file))
    assert tab.total_turn == pytest.approx(2 * math.pi, abs=1e-6)
    assert tab.heading(3.0) == pytest.approx(0.0, abs=1e-9)  # the south straight runs east
    # halfway round the east semicircle (centre (5, 0)) the road runs north
    mid = 0.5 * (tab.edge_start[1] + tab.edge_normal_end[1])
    assert tab.heading(mid) == pytest.approx(math.pi / 2, abs=0.01)
    hs = [tab.heading(0.01 * k) for k in range(int(tab.length / 0.01))]
    # no steps: the 5 degree shape points of the curves are blended (a raw chord heading would jump 0.087 rad);
    # what remains are the net's own wiggles of about 1 degree over 7 mm joins at the junctions
    assert max(abs(b - a) for a, b in zip(hs, hs[1:])) < 0.03


def test_repeated_edge_of_the_crossroad_test_lap() -> None:
    """The test lap drives ring_NE twice (positions 2 and 10): a vehicle on the other occurrence 1 m ahead on
    the same physical road is in front, although its route position differs by half a lap."""
    route = CROSS.vehicle("ego").route
    g = route_geometry(str(CROSS.net_file), route, True)
    tab = route_tables(g, str(CROSS.net_file))
    assert set(tab.occurrences) == {"ring_NE", "ring_WN"}
    i2, i10 = 2, 10
    assert route[i2] == route[i10] == "ring_NE"
    ego = _place(CROSS, "ego", tab.edge_start[i10] + 1.0, 0.0, 0.556)
    target = _place(CROSS, "target", tab.edge_start[i2] + 2.0, 0.0, 0.278)
    assert math.hypot(ego.x - target.x, ego.y - target.y) == pytest.approx(1.0, abs=0.05)
    lab, det = _labels(CROSS, ego, target)
    assert lab["in_front"] and lab["dense"] and det.front_gap == pytest.approx(0.5, abs=0.05)


def test_vehicle_on_another_route_is_related_through_a_shared_edge() -> None:
    """A vehicle on the crossroad's ring-only route, on ring_NE ahead of the ego (test lap), is in front; one on
    an arm the ego's lap does not use is only counted for dense."""
    ego_route = CROSS.vehicle("ego").route
    tab = route_tables(route_geometry(str(CROSS.net_file), ego_route, True), str(CROSS.net_file))
    ring = tuple(CROSS.routes["loop"])
    rtab = route_tables(route_geometry(str(CROSS.net_file), ring, True), str(CROSS.net_file))
    ego = _place(CROSS, "ego", tab.edge_start[2] + 1.0, 0.0, 0.556)
    other = _place(CROSS, "target", rtab.edge_start[ring.index("ring_NE")] + 3.0, 0.5, 0.278, route=ring)
    lab, _ = _labels(CROSS, ego, other)
    assert lab["left"] and not lab["in_front"] and not lab["dense"]  # 2 m ahead, in lane 1
    # E_out is not on the test lap
    out_route = ("E_out", "ring_ES", "S_in", "N_out", "ring_NE", "E_in")
    away = _place(CROSS, "target", 0.5, 0.0, 0.278, route=out_route,
                  spec=replace(CROSS.vehicle("target"), route=out_route, loop=False))
    ego_e = _place(CROSS, "ego", tab.edge_start[ego_route.index("E_in")] + 1.0, 0.0, 0.556)
    lab, det = _labels(CROSS, ego_e, away)
    assert not (lab["in_front"] or lab["behind"] or lab["left"] or lab["right"])
    assert det.n_near == (1 if math.hypot(ego_e.x - away.x, ego_e.y - away.y) <= 1.5 else 0)


def test_right_lane_that_ends_counts_as_no_right_lane(tmp_path: Path) -> None:
    """rightmost_lane in lane 1 when lane 0 is closed to passenger cars here or within lane_end_threshold."""
    (tmp_path / "n.nod.xml").write_text(
        '<nodes><node id="A" x="0" y="0"/><node id="B" x="10" y="0"/><node id="C" x="20" y="0"/></nodes>'
    )
    (tmp_path / "n.edg.xml").write_text(
        '<edges><edge id="e1" from="A" to="B" numLanes="2" width="0.5" speed="1"/>'
        '<edge id="e2" from="B" to="C" numLanes="2" width="0.5" speed="1">'
        '<lane index="0" disallow="passenger"/></edge></edges>'
    )
    subprocess.run(
        [str(netconvert_binary()), "-n", "n.nod.xml", "-e", "n.edg.xml", "-o", "n.net.xml", "--no-turnarounds",
         "--offset.disable-normalization", "--precision", "4"],
        cwd=tmp_path, check=True, capture_output=True,
    )
    sc = replace(OVAL, net_file=tmp_path / "n.net.xml")
    spec = replace(OVAL.vehicle("ego"), route=("e1", "e2"), loop=False)
    tab = route_tables(route_geometry(str(sc.net_file), spec.route, False), str(sc.net_file))
    assert tab.unusable[0] and not tab.unusable[1]
    lane0_closed_at = tab.unusable[0][0][0]
    thr = sc.labels.lane_end_threshold
    for s, expected in [(lane0_closed_at - thr - 0.2, False), (lane0_closed_at - thr + 0.2, True),
                        (lane0_closed_at + 2.0, True)]:
        lab = Labeler("ego", sc.labels, net_file=str(sc.net_file)).compute(
            _world(sc, _place(sc, "ego", s, 0.5, 0.5, spec=spec)))
        assert lab["rightmost_lane"] is expected, (s, lane0_closed_at)


def test_docs_worked_example() -> None:
    """docs/rules.md, Labels, "Worked example": the numbers of the table."""
    ego = _place(OVAL, "ego", 3.0, 0.20, 0.556, dpsi=0.10)
    lab, det = _labels(OVAL, ego, _place(OVAL, "target", 3.9, 0.0, 0.278))
    assert det.half_length == pytest.approx(0.2612, abs=5e-5) and det.half_width == pytest.approx(0.1493, abs=5e-5)
    assert det.lanes == (0, 1) and det.n_near == 1
    assert det.front_gap == pytest.approx(0.389, abs=5e-4) and det.front_required == pytest.approx(0.402, abs=5e-4)
    assert lab == {
        "dense": True, "right": False, "left": False, "in_front": True, "behind": False, "sd_front": False,
        "sd_rear": True, "lane_change": True, "rightmost_lane": True,
        "speed_limit_ok": True, "braking_hard": False, "faster_than_left": False,
    }
    book = RuleBook.from_scenario(OVAL)
    book.reset()
    world = _world(OVAL, ego, _place(OVAL, "target", 3.9, 0.0, 0.278))
    world.time, world.step_length = 10.0, OVAL.step_length
    assert book.step(world)["ego"].total == -1.0
    lab, det = _labels(OVAL, ego, _place(OVAL, "target", 3.92, 0.0, 0.278))
    assert det.front_gap == pytest.approx(0.409, abs=5e-4) and lab["sd_front"]


def test_absent_ego_has_no_labels() -> None:
    st = _place(OVAL, "ego", 3.0, 0.0, 0.5)
    st.present = False
    with pytest.raises(ValueError, match="not present"):
        compute_labels(_world(OVAL, st), "ego")


def test_invalid_parameters_are_rejected() -> None:
    with pytest.raises(ValueError, match="ego_decel"):
        Labeler("ego", replace(OVAL.labels, ego_decel=0.0))
    with pytest.raises(ValueError, match="dense_count"):
        Labeler("ego", replace(OVAL.labels, dense_count=0))


# ---------------------------------------------------------------------------------------------------------------
# real SUMO runs with scripted lateral motions
# ---------------------------------------------------------------------------------------------------------------


def _quintic(tau: float) -> tuple[float, float]:
    """Smooth step 0 -> 1 with zero slope and curvature at both ends, and its derivative."""
    return quintic_step(tau), quintic_step_slope(tau)


class ScriptedLaneChanges(LaneKeepOverride):
    """Constant speed along the lanes; lane changes with a quintic d(s) over `length` m of route, each started
    when the route gap to `other` (centre to centre, + = it is ahead) satisfies the move's condition."""

    def __init__(self, speed: float, moves: list, length: float = LC_LENGTH, other: str = "target") -> None:
        super().__init__(speed=speed)
        self.moves = list(moves)  # [(condition(r_s) -> bool, lane)]
        self.length = length
        self.other = other
        self.active: list[float] | None = None  # [route distance done, d0, d1]
        self.started: list[float] = []  # r_s at each start

    def control(self, world: World, vid: str) -> BumperPose:
        st = world.states[vid]
        g = st.geometry
        frame = g.frame
        o = world.states.get(self.other)
        r_s = float(frame.signed_gap(st.s, o.s)) if o is not None and o.present else math.inf
        if self.active is None and self.moves and self.moves[0][0](r_s):
            _, lane = self.moves.pop(0)
            self.active = [0.0, self._d[vid], g.lane_centre_d(lane)]
            self.started.append(r_s)
        s, d = self._s[vid], self._d[vid]
        stretch = max(1.0 - frame.curvature_at(s) * d, 0.2)
        step = self.speed * world.step_length / stretch
        s = float(frame.wrap(s + step))
        slope = 0.0
        if self.active is not None:
            m = self.active
            m[0] += step
            tau = min(m[0] / self.length, 1.0)
            q, dq = _quintic(tau)
            d = m[1] + (m[2] - m[1]) * q
            slope = (m[2] - m[1]) * dq / self.length / max(1.0 - frame.curvature_at(s) * d, 0.2)
            if tau >= 1.0:
                self.active = None
        self._s[vid], self._d[vid] = s, d
        x, y, psi = frame.pose_at(s, d)
        psi += math.atan(slope)
        half = 0.5 * st.spec.length
        return BumperPose(x + half * math.cos(psi), y + half * math.sin(psi), psi, self.speed)


def _run(sc, driver, until, max_steps: int = 6000):
    """Step the world with a RuleBook until `until(world, rec)` is true; returns (book, records, world info)."""
    book = RuleBook.from_scenario(sc)
    recs = []
    with World(sc, {"ego": driver}) as world:
        world.reset()
        book.reset()
        for _ in range(max_steps):
            world.step()
            out = book.step(world)
            if "ego" not in out:
                continue
            st = world.states["ego"]
            o = world.states.get("target")
            r_s = float(st.geometry.frame.signed_gap(st.s, o.s)) if o is not None and o.present else math.inf
            recs.append(types.SimpleNamespace(r=out["ego"], lane=st.lane, d=st.d, r_s=r_s,
                                              detail=book.labelers["ego"].detail, time=world.time))
            if until(world, recs):
                break
        else:
            raise AssertionError("scripted run did not reach its end condition")
        collisions = list(world.collisions)
    book.finish()
    return book, recs, collisions


def test_left_lane_on_an_empty_road_violates_r1_every_step() -> None:
    ego = replace(OVAL.vehicle("ego"), lane=1, depart_time=0.0)
    sc = replace(OVAL, vehicles=(ego,))
    book, recs, _ = _run(sc, LaneKeepOverride(speed=0.556), lambda w, r: len(r) >= 2500)  # 50 s: 3/4 lap
    assert all(rec.lane == 1 for rec in recs)
    assert all(rec.r.violated == ("R1",) and rec.r.total == -1.0 for rec in recs)
    assert all(not rec.r.labels["dense"] and not rec.r.labels["rightmost_lane"] for rec in recs)
    assert book.compliance() == {"ego": {"R1": 0.0, "R2": 1.0}}
    events = book.events()
    assert len(events) == len(recs) and {e.rule for e in events} == {"R1"}
    assert [e.ego_step for e in events] == list(range(len(recs)))
    assert events[0].time == pytest.approx(recs[0].time) and events[-1].time == pytest.approx(recs[-1].time)


def _cut_in_scenario(gap_s: float):
    """Target in lane 1 at 0.278 m/s; the ego departs behind it in lane 0 at the same speed, `gap_s` [m] of
    route (centre to centre) behind, so the gap stays constant."""
    target = replace(OVAL.vehicle("target"), lane=1)
    ego = replace(OVAL.vehicle("ego"), depart_time=round(gap_s / 0.278, 2), depart_speed=0.278,
                  desired_speed=0.278)
    return replace(OVAL, vehicles=(target, ego))


@pytest.mark.parametrize(("gap_s", "violates"), [(0.65, True), (1.0, False)])
def test_lane_change_into_a_short_gap_violates_r2(gap_s: float, violates: bool) -> None:
    """Both at 0.278 m/s need 0.203 m of bumper gap: 0.65 m centre to centre is 0.15 m (too short), 1.0 m is
    0.5 m (safe). The ego moves into lane 1 behind the target at once."""
    sc = _cut_in_scenario(gap_s)
    drv = ScriptedLaneChanges(0.278, [(lambda r_s: True, 1)], length=2.0)
    book, recs, collisions = _run(sc, drv, lambda w, r: drv.active is None and not drv.moves and len(r) > 50)
    assert collisions == []
    changing = [rec for rec in recs if rec.r.labels["lane_change"]]
    assert len(changing) > 100  # the footprint straddles the boundary for several seconds
    assert not any(rec.r.labels["lane_change"] for rec in recs[-10:])
    r2 = [rec for rec in recs if "R2" in rec.r.violated]
    assert all(rec.r.labels["dense"] for rec in recs)  # the target is always within 1.5 m: R1 holds
    assert book.violations()["ego"]["R1"] == 0
    if violates:
        # every step of the lane change (the footprint reaches into lane 1) sees the target about 0.15 m ahead;
        # turned towards lane 1, the ego's footprint reaches a little further forward (half_length > 0.25)
        in_lane1 = [rec for rec in changing if rec.detail.lanes[1] == 1]
        assert r2 == in_lane1 and len(r2) == len(changing)
        assert all(rec.detail.front_gap == pytest.approx(gap_s - 0.25 - rec.detail.half_length, abs=0.005)
                   for rec in r2)
        assert max(rec.detail.half_length for rec in r2) > 0.26
        assert all(rec.detail.front_required == pytest.approx(0.2027, abs=0.002) for rec in r2)
        assert all(rec.r.total == -1.0 and rec.r.per_rule == {"R1": 0.0, "R2": -1.0} for rec in r2)
        assert book.compliance()["ego"]["R2"] == pytest.approx(1 - len(r2) / len(recs))
        assert [e.ego_step for e in book.events()] == [recs.index(rec) for rec in r2]
    else:
        assert r2 == [] and book.events() == []


def _overtake(left_at: float, right_at: float):
    """Ego (0.556 m/s) catches up with the target (0.278 m/s) in lane 0, changes left when the target is
    `left_at` m ahead, returns right when it is `right_at` m behind (route gap centre to centre).

    The ego departs 14 s after the target (3.9 m behind it), so both triggers lie ahead of its departure.
    """
    drv = ScriptedLaneChanges(0.556, [(lambda r_s: r_s <= left_at, 1), (lambda r_s: r_s <= -right_at, 0)])
    sc = replace(OVAL, vehicles=(OVAL.vehicle("target"), replace(OVAL.vehicle("ego"), depart_time=14.0)))

    def done(world, recs) -> bool:  # back in lane 0, 3 m ahead of the target
        return not drv.moves and drv.active is None and recs[-1].r_s < -3.0

    return drv, _run(sc, drv, done)


def test_clean_overtake_violates_neither_rule() -> None:
    """Change left 2.1 m behind, return right 0.55 m ahead: the centre is in lane 1 only while the target is
    within dense_radius, and while the footprint still overlaps lane 0 the gap to the target stays above the
    safe distance (window at 0.556 m/s with a 3 m lane change: start 2.0-2.2 m behind, return 0.3-0.7 m ahead,
    docs/rules.md)."""
    drv, (book, recs, collisions) = _overtake(2.1, 0.55)
    assert collisions == []
    assert drv.started[0] == pytest.approx(2.1, abs=0.02) and drv.started[1] == pytest.approx(-0.55, abs=0.02)
    assert book.violations() == {"ego": {"R1": 0, "R2": 0}} and book.events() == []
    assert all(rec.r.total == 0.0 for rec in recs)
    lane1 = [rec for rec in recs if rec.lane == 1]
    assert len(lane1) > 300 and all(rec.r.labels["dense"] for rec in lane1)
    assert sum(rec.r.labels["lane_change"] for rec in recs) > 200  # both changes straddle for seconds
    assert any(rec.r.labels["right"] for rec in lane1)  # passing: the target is to the right
    assert min(rec.detail.front_gap - rec.detail.front_required for rec in recs if rec.r.labels["lane_change"]
               and rec.detail.front_id) > 0.0
    assert recs[-1].lane == 0 and recs[-1].r_s < -3.0  # overtaken, back in the rightmost lane
    assert book.compliance() == {"ego": {"R1": 1.0, "R2": 1.0}}


def test_early_overtake_violates_r1_while_alone_in_the_left_lane() -> None:
    """Changing left 3.5 m behind: the ego is in lane 1 with the target farther than dense_radius for a while
    (R1 violated at exactly those steps); the gap ahead is ample, so R2 holds."""
    drv, (book, recs, collisions) = _overtake(3.5, 0.55)
    assert collisions == []
    assert drv.started[0] == pytest.approx(3.5, abs=0.02)
    bad = [rec for rec in recs if "R1" in rec.r.violated]
    assert bad and all(rec.lane == 1 and not rec.r.labels["dense"] for rec in bad)
    assert bad == [rec for rec in recs if rec.lane == 1 and not rec.r.labels["dense"]]
    assert book.violations()["ego"]["R2"] == 0
    assert book.compliance()["ego"]["R1"] == pytest.approx(1 - len(bad) / len(recs))
