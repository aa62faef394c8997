"""RuleBook: per-step rule rewards {-2, -1, 0}, reward presets, compliance fractions, violation events, finish().

Constructed states on the real oval net for exact values; one real SUMO run for the bookkeeping over an episode;
a smoke run of bench_rules.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tprl_sumo import scenario
from tprl_sumo.bench.rules import bench_rules
from tprl_sumo.rules.reward import RuleBook, StepRewards, ViolationEvent
from tprl_sumo.scenario import LabelParams, RewardSpec, RuleSpec
from tprl_sumo.sim.drivers import LaneKeepOverride
from tprl_sumo.sim.route import route_geometry
from tprl_sumo.sim.world import VehicleState, World

ROOT = Path(__file__).resolve().parent.parent
OVAL = scenario.load(ROOT / "scenarios" / "oval_train.toml")
DT = OVAL.step_length


class Stage:
    """A world-like stage of constructed vehicle states on the oval (states, scenario, time, step_length)."""

    def __init__(self, sc=OVAL) -> None:
        self.scenario = sc
        self.step_length = sc.step_length
        self.time = 0.0
        self.states: dict[str, VehicleState] = {}
        self.g = route_geometry(str(sc.net_file), sc.vehicle("ego").route, True)

    def put(self, vid: str, s: float, d: float, v: float, progress: float = 0.0, dpsi: float = 0.0,
            role: str | None = None) -> VehicleState:
        spec = self.scenario.vehicle(vid) if vid in {x.id for x in self.scenario.vehicles} else replace(
            self.scenario.vehicle("ego"), id=vid)
        st = VehicleState(id=vid, spec=spec, geometry=self.g, present=True)
        x, y, psi = self.g.frame.pose_at(s, d)
        st.x, st.y, st.psi, st.s, st.d, st.speed, st.lane = x, y, psi + dpsi, s, d, v, self.g.lane_index(d)
        st.progress = progress
        self.states[vid] = st
        return st

    def tick(self) -> None:
        self.time = round(self.time + self.step_length, 10)


PAPER = [RuleSpec("R1", "G(!dense -> rightmost_lane)"), RuleSpec("R2", "G(lane_change -> sd_front)")]


def _book(rules=PAPER, egos=("ego",), labels: LabelParams | None = None, reward: RewardSpec | None = None):
    book = RuleBook(rules, egos, labels or OVAL.labels, reward, net_file=str(OVAL.net_file))
    book.reset()
    return book


# the four situations of the paper's rules (ego at 0.556 m/s, target 0.278 m/s on the south straight)
def _alone_right(w: Stage) -> None:
    w.put("ego", 3.0, 0.0, 0.556)


def _alone_left(w: Stage) -> None:
    w.put("ego", 3.0, 0.5, 0.556)


def _cut_close(w: Stage) -> None:  # centre in lane 1, footprint over the boundary, target 0.3 m ahead in lane 0
    w.put("ego", 3.0, 0.3, 0.556)
    w.put("target", 3.8, 0.0, 0.278)


def _step(book: RuleBook, w: Stage, setup) -> StepRewards:
    w.states.clear()
    setup(w)
    w.tick()
    return book.step(w)["ego"]


def test_paper_reward_values() -> None:
    book = _book()
    r = _step(book, Stage(), _alone_right)
    assert (r.total, r.per_rule, r.violated, r.progress) == (0.0, {"R1": 0.0, "R2": 0.0}, (), 0.0)
    w = Stage()
    r = _step(book, w, _alone_left)
    assert (r.total, r.per_rule, r.violated) == (-1.0, {"R1": -1.0, "R2": 0.0}, ("R1",))
    r = _step(book, w, _cut_close)
    # the target 0.8 m away makes the ego 'dense', so the left lane is allowed: only R2 is violated
    assert r.labels["dense"] and r.labels["lane_change"] and not r.labels["sd_front"]
    assert (r.total, r.per_rule, r.violated) == (-1.0, {"R1": 0.0, "R2": -1.0}, ("R2",))


def test_both_rules_violated_gives_minus_two() -> None:
    """With dense_count = 2 one close vehicle is not 'dense': the unsafe cut-in then violates R1 and R2."""
    book = _book(labels=replace(OVAL.labels, dense_count=2))
    r = _step(book, Stage(), _cut_close)
    assert (r.total, r.violated) == (-2.0, ("R1", "R2"))


@settings(max_examples=300, deadline=None)
@given(
    s_t=st.floats(-2.0, 2.0), d_e=st.floats(-0.1, 0.6), d_t=st.floats(-0.1, 0.6),
    v_e=st.floats(0.0, 0.6), v_t=st.floats(0.0, 0.6), dpsi=st.floats(-0.3, 0.3),
)
def test_r2_violation_implies_dense_with_the_paper_parameters(s_t, d_e, d_t, v_e, v_t, dpsi) -> None:
    """docs/rules.md: a safe distance below 0.43 m at model speeds keeps an R2 offender within 1.5 m of the
    vehicle ahead, so R1 holds whenever R2 is violated and the paper reward is -1 or 0, never -2."""
    book = _book()
    w = Stage()
    w.put("ego", 3.0, d_e, v_e, dpsi=dpsi)
    w.put("target", 3.0 + s_t, d_t, v_t)
    w.tick()
    r = book.step(w)["ego"]
    if "R2" in r.violated:
        assert r.labels["dense"] and r.violated == ("R2",)
    assert r.total in (-1.0, 0.0)


def test_rule_weights_scale_the_penalty() -> None:
    rules = [RuleSpec("R1", PAPER[0].formula, 2.5), RuleSpec("R2", PAPER[1].formula, 0.0)]
    book = _book(rules, labels=replace(OVAL.labels, dense_count=2))
    r = _step(book, Stage(), _cut_close)
    assert r.per_rule == {"R1": -2.5, "R2": -0.0} and r.total == -2.5 and r.violated == ("R1", "R2")


def test_progress_preset_adds_metres_driven() -> None:
    book = _book(reward=RewardSpec("progress", 0.5))
    w = Stage()
    totals = []
    for k in range(5):
        w.states.clear()
        w.put("ego", 3.0 + 0.01 * k, 0.5, 0.556, progress=0.0111 * k)  # left lane: R1 violated
        w.tick()
        r = book.step(w)["ego"]
        assert r.progress_m == pytest.approx(0.0111 if k else 0.0)  # the first step starts at progress 0
        assert r.progress == pytest.approx(0.5 * r.progress_m)
        assert r.total == pytest.approx(-1.0 + r.progress)
        totals.append(r.total)
    assert sum(totals) == pytest.approx(-5.0 + 0.5 * 0.0111 * 4)
    # the paper preset has no progress term at all
    w.states.clear()
    paper = _book()
    w.put("ego", 3.0, 0.0, 0.556, progress=7.0)
    w.tick()
    r = paper.step(w)["ego"]
    assert r.progress == 0.0 and r.progress_m == pytest.approx(7.0) and r.total == 0.0


def test_inconsistent_reward_specs_are_rejected() -> None:
    with pytest.raises(ValueError, match="preset 'paper' is rules only"):
        _book(reward=RewardSpec("paper", 1.0))
    with pytest.raises(ValueError, match="must be one of paper, progress"):
        _book(reward=RewardSpec("speed", 1.0))
    with pytest.raises(ValueError, match=">= 0"):
        _book(reward=RewardSpec("progress", -1.0))
    with pytest.raises(ValueError, match="unique"):
        _book([PAPER[0], PAPER[0]])
    with pytest.raises(ValueError, match="unknown atom 'desne'"):
        _book([RuleSpec("R9", "G(desne)")])


def test_compliance_and_events() -> None:
    """Two egos over 10 steps: ego in the left lane at steps 2, 3, 7; ego2 always right. Compliance = holding
    fraction, events carry ego, rule, simulation step and time."""
    book = _book(egos=("ego", "ego2"))
    w = Stage()
    w.time = 4.0  # the episode's labelled steps start later than t = 0 (e.g. the ego departs at 4 s)
    for k in range(10):
        w.states.clear()
        w.put("ego", 3.0 + 0.011 * k, 0.5 if k in (2, 3, 7) else 0.0, 0.556)
        w.put("ego2", 20.0 + 0.011 * k, 0.0, 0.556)
        w.tick()
        book.step(w)
    assert book.compliance() == {"ego": {"R1": 0.7, "R2": 1.0}, "ego2": {"R1": 1.0, "R2": 1.0}}
    assert book.violations() == {"ego": {"R1": 3, "R2": 0}, "ego2": {"R1": 0, "R2": 0}}
    assert book.steps() == {"ego": 10, "ego2": 10}
    ev = book.events()
    assert [(e.ego, e.rule, e.ego_step) for e in ev] == [("ego", "R1", 2), ("ego", "R1", 3), ("ego", "R1", 7)]
    assert [e.step for e in ev] == [203, 204, 208]  # 4.0 s / 0.02 s = step 200 before the first labelled step
    assert [e.time for e in ev] == pytest.approx([4.06, 4.08, 4.16])
    assert isinstance(ev[0], ViolationEvent) and not ev[0].at_finish
    assert book.finish() == {"ego": 0.0, "ego2": 0.0}  # G-rules: nothing pending at the end
    assert book.finish() == {"ego": 0.0, "ego2": 0.0} and len(book.events()) == 3  # idempotent


def test_finish_resolves_pending_obligations() -> None:
    """`G(lane_change -> F rightmost_lane)`: an episode that ends in the left lane after a lane change owes the
    return; finish() counts it at the last step and returns its -weight."""
    rules = [RuleSpec("back", "G(lane_change -> F rightmost_lane)", 2.0), PAPER[0]]
    book = _book(rules)
    w = Stage()
    for d in (0.0, 0.2, 0.35, 0.5, 0.5):
        w.states.clear()
        w.put("ego", 3.0, d, 0.556)
        w.tick()
        r = book.step(w)["ego"]
        assert "back" not in r.violated
    assert book.finish() == {"ego": -2.0}
    (last,) = [e for e in book.events() if e.rule == "back"]
    assert (last.ego_step, last.at_finish, last.step) == (4, True, 5)
    # events of one step are in rule order: 'back' (counted by finish) before R1 (counted by step)
    assert [(e.rule, e.at_finish) for e in book.events() if e.ego_step == 4] == [("back", True), ("R1", False)]
    assert book.compliance()["ego"]["back"] == pytest.approx(4 / 5)
    with pytest.raises(RuntimeError, match="after finish"):
        book.step(w)
    book.reset()
    assert book.events() == [] and book.steps() == {"ego": 0}
    assert math.isnan(book.compliance()["ego"]["back"])


def test_absent_egos_are_skipped() -> None:
    book = _book(egos=("ego", "ego2"))
    w = Stage()
    w.put("ego", 3.0, 0.0, 0.5)
    w.put("ego2", 9.0, 0.0, 0.5).present = False  # not departed yet
    w.tick()
    assert set(book.step(w)) == {"ego"}
    assert book.steps() == {"ego": 1, "ego2": 0}
    assert book.finish() == {"ego": 0.0}


def test_from_scenario() -> None:
    book = RuleBook.from_scenario(OVAL)
    assert [r.name for r in book.rules] == ["R1", "R2"] and book.egos == ("ego",)
    assert book.reward_spec.preset == "paper" and book.progress_weight == 0.0
    assert book.label_params == OVAL.labels


def test_real_run_bookkeeping() -> None:
    """A real SUMO episode piece with the progress preset: totals are rule penalties + progress, the progress
    terms add up to the weight times the distance driven, compliance and events match the per-step records."""
    ego = replace(OVAL.vehicle("ego"), lane=1)
    sc = replace(OVAL, vehicles=(OVAL.vehicle("target"), ego), reward=RewardSpec("progress", 2.0))
    book = RuleBook.from_scenario(sc)
    recs: list[tuple[float, StepRewards]] = []
    with World(sc, {"ego": LaneKeepOverride(speed=0.556)}) as world:
        world.reset()
        book.reset()
        for _ in range(1500):  # 30 s: the ego departs at 8 s, then passes the target in lane 1
            world.step()
            out = book.step(world)
            if "ego" in out:
                recs.append((world.time, out["ego"]))
        driven = world.states["ego"].progress
    assert book.finish() == {"ego": 0.0}
    assert recs[0][0] == pytest.approx(8.0 + DT, abs=DT + 1e-9)
    assert len(recs) == book.steps()["ego"]
    for _, r in recs:
        assert r.total == pytest.approx(sum(r.per_rule.values()) + r.progress)
        assert r.per_rule["R1"] == (-1.0 if not r.labels["dense"] else 0.0)  # always in lane 1
        assert r.per_rule["R2"] == 0.0
    assert sum(r.progress for _, r in recs) == pytest.approx(2.0 * driven)
    # progress is measured along the route's reference line (lane 0): on the oval's curves the inner lane 1 is
    # shorter (radius 2.25 vs 2.75), so driving 0.556 m/s there makes more route progress than 0.556 m/s
    assert 0.556 * (len(recs) - 1) * DT < driven < 0.556 * (len(recs) - 1) * DT * 2.75 / 2.25
    dense = sum(r.labels["dense"] for _, r in recs)
    assert 0 < dense < len(recs)  # the target is within 1.5 m only while passing it
    assert book.compliance()["ego"]["R1"] == pytest.approx(dense / len(recs))
    ev = book.events()
    assert [e.ego_step for e in ev] == [k for k, (_, r) in enumerate(recs) if r.violated]
    assert [e.time for e in ev] == pytest.approx([t for t, r in recs if r.violated])


def test_bench_rules_smoke() -> None:
    res = bench_rules(steps=200, repeats=1, warmup=10)
    assert res["scenario"] == "oval_train" and res["vehicles"] == 2 and res["egos"] == ["ego"]
    for key in ("per_step_us", "labels_us", "monitors_us", "two_egos_per_step_us", "catalogue_per_step_us",
                "catalogue_robust_per_step_us"):
        assert 0.0 < res[key] < 1000.0, key
    assert len(res["catalogue_rules"]) >= 6 and set(res["catalogue_violations"]) == {"target", "ego"}
    assert set(res["label_true_fraction"]) >= {"dense", "sd_front"}
