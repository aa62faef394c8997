"""Scale-free settings (issue 13): every length, speed and tolerance follows the vehicle and the net.

The model-car scenarios keep their exact values (factors of exactly 1; the golden runs check the behaviour);
a full-scale scenario gets its settings from its own cars and lanes, and the rule policy overtakes there
without a collision or an off-road step (real SUMO).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from tprl_sumo import scenario
from tprl_sumo.envs.core import SCALED_SETTINGS, scaling_reference
from tprl_sumo.planning.driver import DriverConfig
from tprl_sumo.planning.hybrid_astar import HybridAStar, PlannerConfig
from tprl_sumo.planning.road import Corridor
from tprl_sumo.planning.vehicle import VehicleParams
from tprl_sumo.scaling import DIMENSIONS, REFERENCE, Scale, scaled

REPO = Path(__file__).resolve().parents[1]
FULL = Scale.of(4.5, 3.5, 25.0)  # the highway_ring ego


@pytest.mark.parametrize("cls", SCALED_SETTINGS, ids=lambda c: c.__name__)
def test_every_setting_declares_how_it_scales(cls):
    names = [f.name for f in dataclasses.fields(cls) if not f.name.startswith("_")]
    table, fixed = cls.SCALING, set(cls.UNSCALED)
    assert not set(table) & fixed, "a setting is both scaled and unscaled"
    missing = [n for n in names if n not in table and n not in fixed]
    assert not missing, f"{cls.__name__}: say how {missing} scale (SCALING) or that they do not (UNSCALED)"
    assert set(table) | fixed <= set(names)
    for dim in table.values():
        for d in dim if isinstance(dim, tuple) else (dim,):
            assert d in DIMENSIONS


def test_the_model_car_is_the_reference_and_keeps_every_value():
    ref = Scale.of(REFERENCE.length, REFERENCE.lane_width, REFERENCE.speed)
    assert ref.is_reference
    for cls in SCALED_SETTINGS:
        cfg = cls()
        assert scaled(cfg, ref) is cfg
    for name in ("oval_train", "crossroad_test"):
        sc = scenario.load(name)
        ego = sc.egos[0]
        assert Scale.of(ego.length, 0.5, ego.desired_speed).is_reference
        assert sc.labels == dataclasses.replace(scenario.LabelParams(), dense_radius=sc.labels.dense_radius)


def test_full_scale_values_follow_their_rules():
    cfg = scaled(DriverConfig(), FULL)
    v, b, w = 25.0 / 0.556, 4.5 / 0.5, 3.5 / 0.5
    assert cfg.sensing_range == pytest.approx(10.0 * v)
    assert cfg.follow_min_gap == pytest.approx(0.15 * b)
    assert cfg.completion_d_tol == pytest.approx(0.06 * w)
    assert cfg.completion_heading_tol == pytest.approx(0.08 * w / v)
    assert cfg.follow_headway == 1.0 and cfg.prediction_horizon == 12.0  # times stay times
    p = cfg.planner
    assert p.lane_change_length == pytest.approx(3.0 * v)  # 135 m: 5.4 s at 25 m/s, as on the model car
    assert p.curvature_offsets[1] == pytest.approx(0.15 * w / v**2)
    assert p.shot_delays == pytest.approx(tuple(x * v for x in PlannerConfig().shot_delays))
    assert p.heading_bins == round(72 * v / w) and p.primitive_samples == round(4 * v / b)
    assert cfg.mpc.w_lat == pytest.approx(400.0 / w**2) and cfg.mpc.max_nominal_dev[1] == 0.5
    assert cfg.brake.predict_range == pytest.approx(2.5 * v) and cfg.brake.ttc == 1.0
    # as given, in SI units, when asked
    assert DriverConfig(scale_free=False).for_vehicle(scenario.load("highway_ring").egos[0], 3.5).sensing_range == 10


def test_label_parameters_left_out_follow_the_ego_and_the_vehicles():
    sc = scenario.load("highway_ring")
    v = 25.0 / 0.556
    assert sc.labels.relation_range == pytest.approx(5.0 * v)
    assert sc.labels.dense_radius == pytest.approx(1.5 * v)
    assert sc.labels.min_safe_gap == pytest.approx(0.1 * 9.0)
    assert sc.labels.ego_decel == 4.5 and sc.labels.other_decel == 9.0
    # a key given in the file wins
    text = (scenario.resolve_path("highway_ring")).read_text() + "\n[labels]\nrelation_range = 80.0\n"
    sc2 = scenario.loads(text, base_dir=scenario.resolve_path("highway_ring").parent)
    assert sc2.labels.relation_range == 80.0 and sc2.labels.dense_radius == sc.labels.dense_radius


def test_the_curvature_table_resolves_a_full_size_cars_lane_change():
    import numpy as np

    from tprl_sumo.sim.frenet import FrenetFrame

    frame = FrenetFrame(np.array([[0.0, 0.0], [500.0, 0.0]]))
    params = VehicleParams(length=4.5, width=1.8, wheelbase=2.7, max_steer=0.6, max_steer_rate=0.6, max_accel=2.6,
                           max_decel=4.5, emergency_decel=9.0, max_speed=37.5)
    cfg = scaled(PlannerConfig(), FULL)
    planner = HybridAStar(Corridor(frame, 3.5, 3, net_scale=7.0), params, cfg)
    smallest = min(abs(k) for k in cfg.curvature_offsets if k)
    assert planner._kstep <= smallest / 3.0
    model = HybridAStar(Corridor(frame, 0.5, 2), VehicleParams(), PlannerConfig())
    assert len(model._ktab) == PlannerConfig().curvature_table  # the model car's table is unchanged


def test_observation_range_follows_the_ego(tmp_path):
    from tprl_sumo.envs.core import make_parallel_env

    for name, expected in (("oval_train", 10.0), ("highway_ring", 10.0 * 25.0 / 0.556)):
        env = make_parallel_env(name, variant="tprl")
        try:
            obs, infos = env.reset(seed=1)
            a = env.possible_agents[0]
            assert env.sensing_range(a) == pytest.approx(expected, rel=0, abs=1e-12 if name == "oval_train" else 1e-9)
            si = infos[a]["obs_si"]
            assert abs(si[0]) <= env.sensing_range(a) + 1e-6
            assert obs[a][4] == pytest.approx(si[4] / env.scenario.egos[0].desired_speed)
        finally:
            env.close()


def test_docs_list_every_scaled_setting():
    text = (REPO / "docs" / "scenarios.md").read_text()
    assert scaling_reference() in text, "docs/scenarios.md is out of date: paste scaling_reference() into it"


@pytest.mark.slow
def test_full_scale_rule_policy_overtakes_safely_and_keep_follows(tmp_path):
    from tprl_sumo.evaluation.evaluate import evaluate

    rule = evaluate("rule", scenario_path="highway_ring", laps=2, out_dir=str(tmp_path / "rule"), progress=False)
    keep = evaluate("keep", scenario_path="highway_ring", laps=2, out_dir=str(tmp_path / "keep"), progress=False)
    for m in (rule, keep):
        assert m["collisions"] == 0 and m["off_road_steps"] == 0 and m["laps_completed"] == 2
    assert rule["commands"]["accepted"] >= 2  # it overtakes: at least one accepted lane change per lap
    assert rule["time_cost_s"] < keep["time_cost_s"]
    assert math.isfinite(rule["rule_compliance"]["R1"])


@pytest.mark.slow
def test_a_policy_trained_on_the_oval_drives_the_full_scale_ring(tmp_path):
    """The observation means the same at any scale, so an oval policy loads and acts on the highway ring."""
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.training import train
    from tprl_sumo.evaluation.evaluate import evaluate

    cfg = TrainConfig().with_overrides({"env.scenario": "oval_train", "run.steps_per_epoch": 600, "run.epochs": 1,
                                        "env.max_episode_time": 20.0, "run.progress": False,
                                        "run.tensorboard": False})
    train(cfg, tmp_path / "run")
    m = evaluate(str(tmp_path / "run"), scenario_path="highway_ring", laps=1, out_dir=str(tmp_path / "ev"),
                 progress=False)
    assert m["collisions"] == 0 and m["off_road_steps"] == 0 and m["laps_completed"] == 1
