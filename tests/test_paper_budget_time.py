"""tools/paper_budget_time.py: the reproduction's scheduler replayed on job times, and its reading of a
reproduce directory (a tiny one written here with the files `tprl reproduce` writes)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from tprl_sumo.evaluation.reproduce import BUDGETS, plan_jobs

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("paper_budget_time", ROOT / "tools" / "paper_budget_time.py")
assert _spec is not None and _spec.loader is not None
pbt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pbt)


def test_makespan_replays_first_ready_first():
    jobs = [("a", None, 3.0), ("b", None, 1.0), ("c", "b", 5.0), ("d", "a", 1.0)]
    assert pbt.makespan(jobs, 1) == 10.0
    assert pbt.makespan(jobs, 2) == 6.0  # b ends at 1, c runs 1..6; a ends at 3, d runs 3..4
    assert pbt.makespan(jobs, 8) == 6.0


def _reproduction(tmp_path: Path) -> Path:
    """A finished tiny-budget PPO tprl reproduction's files: 3 epochs of 2 s, each job 10 s."""
    out = tmp_path / "repro"
    budget = BUDGETS["tiny"]
    (out).mkdir()
    (out / "reproduce.json").write_text(json.dumps({"budget": "tiny", "spec": {"epochs": 1, "eval_laps": 1},
                                                    "algos": ["ppo"], "variants": ["tprl"]}))
    jobs = plan_jobs(budget, out, ("ppo",), ("tprl",))
    for j in jobs:
        if j.kind == "train":
            j.out.mkdir(parents=True)
            (j.out / "metrics.csv").write_text("epoch,time_epoch_s\n1,2.0\n")
    (out / "summary.json").write_text(json.dumps({"job_s": {j.name: 10.0 for j in jobs}}))
    return out


def test_estimate_of_the_whole_grid_marks_what_is_estimated(tmp_path):
    out = _reproduction(tmp_path)
    with pytest.raises(pbt.Missing, match="no measured ppo training of 'no-skip' or 'period-skip'"):
        pbt.estimate(out, "tiny", [1], {})
    res = pbt.estimate(out, "tiny", [1, 100], {("ppo", "no-skip"): 4.0, ("ddqn", "no-skip"): 6.0},
                       {("ddqn", "tprl"): (("ppo", "tprl"), 2.0)},
                       variants=("tprl", "tprl-mean", "no-skip"))
    js = res["jobs_s"]
    assert js["train_ppo_tprl_s0"] == {"measured": 10.0, "quiet": 2.0, "source": "measured"}  # 1 epoch of 2 s
    assert js["train_ppo_tprl-mean_s0"]["source"] == "as ppo tprl: measured"
    assert js["train_ppo_no-skip_s0"]["measured"] == 4.0 and js["train_ppo_no-skip_s0"]["source"] == "--epoch-s"
    assert js["train_ddqn_tprl_s0"]["measured"] == 20.0 and js["train_ddqn_tprl_s0"]["quiet"] == 4.0
    assert js["eval_ddqn_tprl_s0"]["source"] == "mean evaluation of tprl"
    assert js["eval_ppo_no-skip_s0"]["source"] == "mean evaluation of every variant"
    with pytest.raises(pbt.Missing, match="ddqn training of 'no-skip'"):
        pbt.estimate(out, "tiny", [1], {("ppo", "no-skip"): 4.0}, {("ddqn", "tprl"): (("ppo", "tprl"), 2.0)})
    one, many = res["rows"]
    assert one["measured"]["wall_h"] == pytest.approx(sum(x["measured"] for x in js.values()) / 3600)
    # unlimited cores: the longest training (ddqn tprl, 20 s) then its evaluation (10 s)
    assert many["measured"]["wall_h"] == pytest.approx(30.0 / 3600) == many["measured"]["critical_path_h"]


def test_command_line_errors_exit_2(tmp_path, capsys):
    assert pbt.main([str(tmp_path)]) == 2
    assert "reproduce.json: not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pbt.main([str(tmp_path), "--epoch-s", "ppo:tprl"])
    assert "expected ALGO:VARIANT=SECONDS" in capsys.readouterr().err
