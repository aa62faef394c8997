"""Label robustness: its sign agrees with the Boolean label at every step of real SUMO runs (no mocks).

Four runs on the oval cover every label both true and false: a lane change into a short gap (sd_front false),
a scripted overtake on the left (lane changes, dense, the relations, sd_rear at the cut back in), a pass on
the right of a slow target in the left lane (faster_than_left), and the planner's rule policy driving behind
the target (braking; speed_limit_ok with a limit just below the ego's speed). At every labelled step:
robustness > 0 => the label is true, < 0 => false.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from test_labels import OVAL, ScriptedLaneChanges, _cut_in_scenario

from tprl_sumo.ltl import KNOWN_ATOMS
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.rules.labels import Labeler
from tprl_sumo.sim.world import World


def _record(sc, driver, steps: int) -> list[tuple[dict[str, bool], dict[str, float]]]:
    """(labels, robustness) of the ego at every step it is present."""
    labeler = Labeler("ego", sc.labels, net_file=str(sc.net_file), robust=True)
    plain = Labeler("ego", sc.labels, net_file=str(sc.net_file))
    out = []
    with World(sc, {"ego": driver}) as world:
        world.reset()
        labeler.reset()
        plain.reset()
        for _ in range(steps):
            world.step()
            if not world.states["ego"].present:
                continue
            labels = labeler.compute(world)
            assert labels == plain.compute(world)  # computing the robustness leaves the labels as they are
            out.append((labels, dict(labeler.robustness)))
    return out


@pytest.fixture(scope="module")
def runs() -> list[tuple[dict[str, bool], dict[str, float]]]:
    # back right as soon as level with the target: the cut-in leaves it less than its safe distance (sd_rear)
    left = ScriptedLaneChanges(0.556, [(lambda r_s: r_s <= 2.1, 1), (lambda r_s: r_s <= 0.0, 0)])
    overtake = replace(OVAL, vehicles=(OVAL.vehicle("target"), replace(OVAL.vehicle("ego"), depart_time=14.0)))
    right = replace(OVAL, vehicles=(replace(OVAL.vehicle("target"), lane=1),
                                    replace(OVAL.vehicle("ego"), depart_time=14.0)))
    params = replace(OVAL.labels, speed_limit=0.55, brake_threshold=0.05)
    planner = replace(OVAL, labels=params)
    cut_in = ScriptedLaneChanges(0.278, [(lambda r_s: True, 1)], length=2.0)  # into a gap below d_safe
    return (
        _record(_cut_in_scenario(0.65), cut_in, 600)
        + _record(overtake, left, 2600)
        + _record(right, ScriptedLaneChanges(0.556, []), 2600)
        + _record(planner, PlannerDriver(policy=RulePolicy()), 3000)
    )


def test_robustness_sign_agrees_with_every_label_at_every_step(runs) -> None:
    assert len(runs) > 5000
    for labels, rob in runs:
        assert set(rob) == KNOWN_ATOMS
        for atom, value in rob.items():
            assert not math.isnan(value)
            if value > 0:
                assert labels[atom], (atom, value)
            elif value < 0:
                assert not labels[atom], (atom, value)


def test_every_label_is_seen_true_and_false(runs) -> None:
    for atom in sorted(KNOWN_ATOMS):
        seen = {labels[atom] for labels, _ in runs}
        assert seen == {True, False}, atom


def test_robustness_is_in_si_units_and_clipped(runs) -> None:
    cap = OVAL.labels.relation_range
    assert all(abs(v) <= cap for _, rob in runs for v in rob.values())
    # gap minus the required safe distance [m] behind the target is well below a metre while following
    following = [rob["sd_front"] for labels, rob in runs if labels["in_front"] and not labels["lane_change"]]
    assert following and min(abs(v) for v in following) < 1.0
    # speed margin [m/s]: the planner's ego at about 0.556 m/s against the 0.55 m/s limit of the third run
    assert any(-0.05 < rob["speed_limit_ok"] < 0.0 for _, rob in runs)


# ---------------------------------------------------------------------------------------------------------------
# the new labels and some robustness values on constructed states of the oval (south straight, road east)


def _robust(*states, params=None):
    from test_labels import _world

    lb = Labeler("ego", params or OVAL.labels, net_file=str(OVAL.net_file), robust=True)
    labels = lb.compute(_world(OVAL, *states))
    return labels, lb.robustness


def test_speed_limit_and_hard_braking() -> None:
    from test_labels import _place

    ego = _place(OVAL, "ego", 3.0, 0.0, 0.65)
    ego.accel = -0.8
    labels, rob = _robust(ego)
    assert not labels["speed_limit_ok"] and rob["speed_limit_ok"] == pytest.approx(0.6 - 0.65)  # [m/s]
    assert labels["braking_hard"] and rob["braking_hard"] == pytest.approx(0.8 - 0.5)  # [m/s^2]
    ego.speed, ego.accel = 0.5, -0.2
    labels, rob = _robust(ego)
    assert labels["speed_limit_ok"] and rob["speed_limit_ok"] == pytest.approx(0.1)
    assert not labels["braking_hard"] and rob["braking_hard"] == pytest.approx(-0.3)


@pytest.mark.parametrize(
    ("ds", "v_other", "passing", "margin"),
    [
        (0.5, 0.278, True, min(0.25, 1.0 - 0.5, 0.556 - 0.278 - 0.05)),  # alongside and faster: 0.228 m/s
        (1.5, 0.278, False, 1.0 - 1.5),  # too far ahead to be passed: -0.5 m
        (0.2, 0.55, False, 0.556 - 0.55 - 0.05),  # not faster by the margin: -0.044 m/s
    ],
)
def test_faster_than_left(ds: float, v_other: float, passing: bool, margin: float) -> None:
    from test_labels import _place

    ego = _place(OVAL, "ego", 3.0, 0.0, 0.556)
    target = _place(OVAL, "target", 3.0 + ds, 0.5, v_other)  # in lane 1, left of the ego
    labels, rob = _robust(ego, target)
    assert labels["left"] and labels["faster_than_left"] is passing
    assert rob["faster_than_left"] == pytest.approx(margin)
    # lane relations are discrete: one lane to the left is a lateral margin of (1 - 1/2) lane widths
    assert rob["left"] == pytest.approx(min(0.25, 5.0 - ds)) and rob["right"] == pytest.approx(-0.75)


def test_docs_worked_example_robustness() -> None:
    """docs/rules.md, "Label robustness": the worked example's state."""
    from test_labels import _place

    ego = _place(OVAL, "ego", 3.0, 0.20, 0.556, dpsi=0.10)
    labels, rob = _robust(ego, _place(OVAL, "target", 3.9, 0.0, 0.278))
    assert rob["sd_front"] == pytest.approx(0.389 - 0.402, abs=5e-4)  # gap - d_safe [m]
    assert rob["dense"] == pytest.approx(1.5 - math.hypot(0.9, 0.2), abs=1e-3)  # r_dense - distance [m]
    assert rob["lane_change"] == pytest.approx(min(0.3493 - 0.25, 0.25 - 0.0507), abs=5e-4)  # over the boundary
    assert rob["rightmost_lane"] == pytest.approx(0.25 - 0.20)  # the centre is 5 cm right of lane 1
    assert rob["sd_rear"] == 5.0  # nobody behind: clipped at relation_range
