"""Evaluation metrics on hand-built traces; `tprl evaluate` and `tprl report` on real runs; bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tprl_sumo.cli import main
from tprl_sumo.envs.metrics import METRIC_KEYS, compute_metrics

ROOT = Path(__file__).resolve().parent.parent
CROSS = ROOT / "scenarios" / "crossroad_test.toml"


def _row(ego="ego", r1=0, r2=0, eb=0, accepted=""):
    return {"ego": ego, "violated_R1": r1, "violated_R2": r2, "emergency_brake": eb, "accepted": accepted}


def test_metrics_on_hand_built_trace() -> None:
    trace = [
        _row(r1=1), _row(r1=1), _row(), _row(r2=1, accepted=1),   # 4 steps: R1 holds 2, R2 holds 3
        _row(eb=1), _row(eb=1), _row(), _row(eb=1, accepted=0),   # brake: two rising edges
        _row(ego="other", eb=1), _row(ego="other", eb=1),          # another ego: one more activation
    ]
    m = compute_metrics(trace, ["R1", "R2"], laps_completed=2, time_cost_s=123.4, collisions=1, sim_steps=500)
    assert tuple(m) == METRIC_KEYS
    assert m["rule_compliance"] == {"R1": pytest.approx(8 / 10), "R2": pytest.approx(9 / 10)}
    assert m["emergency_brakes"] == 3
    assert m["emergency_brake_rate"] == pytest.approx(1.5)
    assert m["commands"] == {"accepted": 1, "refused": 1}
    assert (m["time_cost_s"], m["collisions"], m["laps_completed"], m["sim_steps"]) == (123.4, 1, 2, 500)


def test_metrics_read_csv_strings() -> None:
    trace = [{"ego": "e", "violated_R1": "1", "emergency_brake": "0", "accepted": ""},
             {"ego": "e", "violated_R1": "0", "emergency_brake": "1", "accepted": "0"}]
    m = compute_metrics(trace, ["R1"], laps_completed=0, time_cost_s=1.0, collisions=0, sim_steps=2)
    assert m["rule_compliance"]["R1"] == 0.5 and m["emergency_brakes"] == 1
    assert m["commands"] == {"accepted": 0, "refused": 1}


def test_evaluate_rule_and_report(tmp_path: Path, capsys) -> None:
    ev = tmp_path / "rule"
    assert main(["evaluate", "rule", "--scenario", str(CROSS), "--out", str(ev), "--laps", "1", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(metrics) == set(METRIC_KEYS)
    assert metrics["laps_completed"] == 1 and metrics["collisions"] == 0
    assert metrics["commands"]["accepted"] >= 1
    for f in ("metrics.json", "trace.csv", "events.json", "plans.json", "eval.json", "recording/steps.csv",
              "recording/fcd.xml", "recording/meta.json"):
        assert (ev / f).is_file(), f
    # metrics.json agrees with its own trace
    import csv

    with (ev / "trace.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    again = compute_metrics(rows, ["R1", "R2"], laps_completed=metrics["laps_completed"],
                            time_cost_s=metrics["time_cost_s"], collisions=metrics["collisions"],
                            sim_steps=metrics["sim_steps"])
    assert again == metrics
    # each rule's robustness per step: its sign agrees with the verdict; mean and min in metrics.json
    for rule in ("R1", "R2"):
        values = [float(r[f"robustness_{rule}"]) for r in rows]
        assert all((v < 0) == (r[f"violated_{rule}"] == "1") for v, r in zip(values, rows) if v != 0)
        assert metrics["rule_robustness"][rule] == {"mean": pytest.approx(sum(values) / len(values)),
                                                    "min": min(values)}
    # SUMO had the ego on its network, on our lane, every step (1 crossroad lap, lane 1 through junctions);
    # the count agrees with the recording's own lane IDs
    info = json.loads((ev / "eval.json").read_text())
    meta = json.loads((ev / "recording" / "meta.json").read_text())
    with (ev / "recording" / "steps.csv").open() as fh:
        empty = sum(1 for r in csv.DictReader(fh) if r["id"] == "ego" and r["lane_id"] == "")
    assert info["sumo_offnet_steps"] == meta["sumo_offnet_steps"] == {"ego": empty} == {"ego": 0}
    assert info["egos"]["ego"]["sumo_offnet_steps"] == 0
    assert info["sumo_wrong_lane_steps"] == meta["sumo_wrong_lane_steps"] == {"ego": 0}
    rep = tmp_path / "report"
    assert main(["report", str(ev), "--out", str(rep)]) == 0
    assert (rep / "test_metrics.png").stat().st_size > 0
    assert (rep / "robustness.png").stat().st_size > 0
    assert "| rule |" in (rep / "results.md").read_text()


def test_robustness_metrics_on_hand_built_trace() -> None:
    rows = [{"ego": "e", "violated_R": "0", "robustness_R": "0.5"}, {"ego": "e", "violated_R": "1", "robustness_R":
            "-0.25"}, {"ego": "e", "violated_R": "0", "robustness_R": ""}]
    m = compute_metrics(rows, ["R", "S"], laps_completed=1, time_cost_s=1.0, collisions=0, sim_steps=3)
    assert m["rule_robustness"] == {"R": {"mean": 0.125, "min": -0.25}, "S": None}


def test_evaluate_bad_inputs(tmp_path: Path, capsys) -> None:
    assert main(["evaluate", str(tmp_path / "missing_run"), "--out", str(tmp_path / "e")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "x").write_text("keep me")
    assert main(["evaluate", "keep", "--out", str(occupied)]) == 2
    assert (occupied / "x").read_text() == "keep me"
    assert main(["evaluate", "keep", "--out", str(tmp_path / "z"), "--laps", "0"]) == 2
    assert not (tmp_path / "z").exists()
    assert main(["report", str(tmp_path / "nothing_here"), "--out", str(tmp_path / "r")]) == 2


OVAL = ROOT / "scenarios" / "oval_train.toml"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A real (tiny) TPRL PPO training run on the oval."""
    run = tmp_path_factory.mktemp("pipeline") / "run"
    assert main(["train", "--scenario", str(OVAL), "--algo", "ppo", "--variant", "tprl", "--seed", "0",
                 "--epochs", "1", "--steps-per-epoch", "1500", "--out", str(run), "--no-progress"]) == 0
    return run


def test_train_evaluate_report_pipeline(tiny_run: Path, tmp_path: Path) -> None:
    ev = tmp_path / "eval"
    assert main(["evaluate", str(tiny_run), "--scenario", str(OVAL), "--laps", "1", "--out", str(ev)]) == 0
    m = json.loads((ev / "metrics.json").read_text())
    info = json.loads((ev / "eval.json").read_text())
    assert m["laps_completed"] == 1 and info["policy"]["kind"] == "learned" and info["variant"] == "tprl"
    # a tprl policy decides once per period: commands only at multiples of N simulation steps after the start
    import csv

    with (ev / "trace.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh)]
    steps = [int(r["step"]) for r in rows if r["accepted"] != ""]
    assert steps, "the policy commanded something"
    assert all((s - steps[0]) % 300 == 0 for s in steps)
    rep = tmp_path / "report"
    assert main(["report", str(tiny_run), str(ev), "--out", str(rep)]) == 0
    for f in ("training_return.png", "training_rules.png", "test_metrics.png", "results.md"):
        assert (rep / f).is_file(), f
    assert "| ppo | tprl | 1 |" in (rep / "results.md").read_text()


def test_checkpoint_with_another_observation_size(tiny_run: Path, tmp_path: Path, capsys) -> None:
    import torch

    rec = torch.load(tiny_run / "policy.pt", weights_only=True)
    inner = rec.get("policy", rec)
    inner["obs_size"] = 11
    bad = tmp_path / "policy_other_obs.pt"
    torch.save(rec, bad)
    assert main(["evaluate", str(bad), "--scenario", str(OVAL), "--laps", "1", "--out", str(tmp_path / "e")]) == 2
    assert str(bad) in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_scenario_without_the_policys_rules(tiny_run: Path, tmp_path: Path, capsys) -> None:
    text = OVAL.read_text().replace('name = "R1"', 'name = "KeepRight"')
    sc = tmp_path / "renamed_rules.toml"
    sc.write_text(text.replace('net = "oval"', 'net = "oval"'))
    assert main(["evaluate", str(tiny_run), "--scenario", str(sc), "--laps", "1", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "missing: ['R1']" in err


@pytest.mark.slow
def test_reproduce_runs_resumes_and_guards_its_directory(tmp_path: Path, capsys) -> None:
    """`tprl reproduce` on a part of the comparison (tiny budget, PPO tprl): every job, the report, then a second
    call that runs nothing; other settings on the same directory, or a foreign directory, exit 2."""
    out = tmp_path / "rep"
    args = ["reproduce", "--budget", "tiny", "--out", str(out), "--algos", "ppo", "--variants", "tprl",
            "--workers", "2"]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished"] == summary["jobs"] == 5 and not summary["failed"]  # rule, keep, train, 2 evals
    assert set(summary["job_s"]) == {"eval_rule", "eval_keep", "train_ppo_tprl_s0", "eval_ppo_tprl_s0",
                                     "eval_ppo_tprl_s0_sampled"}
    ev = json.loads((out / "evals" / "ppo_tprl_s0_sampled" / "eval.json").read_text())
    assert ev["policy"]["actions"] == "sample"
    m = json.loads((out / "evals" / "ppo_tprl_s0" / "metrics.json").read_text())
    assert set(m) == set(METRIC_KEYS) and m["laps_completed"] >= 1
    assert (out / "report" / "results.md").is_file() and (out / "report" / "test_metrics.png").is_file()
    assert "| ppo | tprl |" in (out / "report" / "results.md").read_text()
    assert "| ppo sampled | tprl |" in (out / "report" / "results.md").read_text()
    assert (out / "report" / "test_metrics_sampled.png").is_file()

    assert main(args) == 0  # resumed: everything is done, nothing runs again
    assert json.loads((out / "summary.json").read_text())["job_s"] == {}

    capsys.readouterr()
    assert main(args[:-4] + ["--variants", "no-skip"]) == 2
    assert "other settings (variants;" in capsys.readouterr().err
    assert main(["reproduce", "--budget", "tiny", "--out", str(out), "--epochs", "3", "--algos", "ppo",
                 "--variants", "tprl"]) == 2
    assert "epochs" in capsys.readouterr().err
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "x.txt").write_text("keep me")
    assert main(["reproduce", "--budget", "tiny", "--out", str(tmp_path / "foreign")]) == 2
    assert "is not a reproduction" in capsys.readouterr().err
    assert (tmp_path / "foreign" / "x.txt").read_text() == "keep me"
    assert main(["reproduce", "--budget", "tiny", "--out", str(tmp_path / "n"),
                 "--train-scenario", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err


def test_sampled_evaluation_is_seeded(tiny_run: Path, tmp_path: Path, capsys) -> None:
    """--actions sample draws commands from the policy, reproducibly for one seed; baselines cannot sample."""
    def trace(name: str, seed: str) -> list[str]:
        ev = tmp_path / name
        assert main(["evaluate", str(tiny_run), "--scenario", str(OVAL), "--laps", "1", "--seed", seed,
                     "--actions", "sample", "--out", str(ev)]) == 0
        assert json.loads((ev / "eval.json").read_text())["policy"]["actions"] == "sample"
        return [line for line in (ev / "trace.csv").read_text().splitlines()]

    a, b = trace("a", "5"), trace("b", "5")
    assert a == b
    capsys.readouterr()
    assert main(["evaluate", "rule", "--scenario", str(OVAL), "--laps", "1", "--actions", "sample",
                 "--out", str(tmp_path / "c")]) == 2
    assert "only learned policies sample" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
