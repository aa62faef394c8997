"""Learning, not just running: a short training of the `tuned` preset drives better than keeping the lane.

Real SUMO, a real training (about 400k simulation steps: minutes, hence slow); no timing is asserted.
"""

from __future__ import annotations

import pytest

from tprl_sumo.agents import train
from tprl_sumo.agents.config import load_config
from tprl_sumo.evaluation.evaluate import evaluate

#: a short tuned training: the preset's epsilon schedule (15 epochs) plus five epochs of exploiting
SHORT = {"run.epochs": 20, "run.progress": False, "run.seed": 0}


@pytest.mark.slow
def test_a_short_tuned_training_beats_keep_lane_and_obeys_r1(tmp_path):
    """Greedy on the oval (the paper's one-target training scenario, 2 laps): less time than keep-lane, that is,
    it overtakes, with R1 compliance >= 0.9."""
    cfg = load_config("tuned").with_overrides(SHORT)
    train(cfg, tmp_path / "run")
    learned = evaluate(str(tmp_path / "run"), "oval_train", tmp_path / "ev", laps=2, seed=0, progress=False)
    keep = evaluate("keep", "oval_train", tmp_path / "keep", laps=2, seed=0, progress=False)
    print(f"tuned (20 epochs): R1 {learned['rule_compliance']['R1']:.3f}, time {learned['time_cost_s']:.1f} s, "
          f"lane changes {learned['commands']['accepted']}; keep: time {keep['time_cost_s']:.1f} s")
    assert learned["laps_completed"] == keep["laps_completed"] == 2
    assert learned["commands"]["accepted"] >= 2  # at least one overtake: out and back
    assert learned["time_cost_s"] < 0.9 * keep["time_cost_s"]
    assert learned["rule_compliance"]["R1"] >= 0.9
    assert learned["collisions"] == 0
