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


@pytest.fixture(scope="module")
def tiny_eval(tiny_run: Path, tmp_path_factory) -> Path:
    """`tiny_run`'s policy evaluated for one lap on the oval."""
    ev = tmp_path_factory.mktemp("tiny_eval") / "eval"
    assert main(["evaluate", str(tiny_run), "--scenario", str(OVAL), "--laps", "1", "--out", str(ev)]) == 0
    return ev


def test_train_evaluate_report_pipeline(tiny_run: Path, tiny_eval: Path, tmp_path: Path) -> None:
    ev = tiny_eval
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


def _md_table(text: str, heading: str) -> list[dict[str, str]]:
    """The rows of the markdown table under `heading` in results.md, by column header."""
    lines = text.split(heading + "\n\n", 1)[1].split("\n\n", 1)[0].splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return [dict(zip(head, (c.strip() for c in line.strip("|").split("|")))) for line in lines[2:]]


def _copy_eval(src: Path, dst: Path, metrics: dict | None = None, policy: dict | None = None) -> None:
    """An evaluation directory (metrics.json + eval.json) from a real one, with some values replaced."""
    dst.mkdir()
    m = json.loads((src / "metrics.json").read_text()) | (metrics or {})
    info = json.loads((src / "eval.json").read_text())
    info["policy"] |= policy or {}
    (dst / "metrics.json").write_text(json.dumps(m))
    (dst / "eval.json").write_text(json.dumps(info))


def test_report_steps_wall_time_and_per_evaluation_table(tiny_run: Path, tiny_eval: Path, tmp_path: Path) -> None:
    """Curves against simulation steps and wall time; the per-evaluation table with the time cost over the
    rule-based reference's of the same laps (the mean of two) and lane changes per lap; wall time and processes
    per run. A run from before sim_steps / wall_s: curves per epoch, no wall-time figure."""
    rule = tmp_path / "rule"
    assert main(["evaluate", "rule", "--scenario", str(OVAL), "--laps", "1", "--out", str(rule)]) == 0
    rule_t = json.loads((rule / "metrics.json").read_text())["time_cost_s"]
    _copy_eval(rule, tmp_path / "rule_slow", {"time_cost_s": 2 * rule_t})
    _copy_eval(tiny_eval, tmp_path / "two_laps", {"laps_completed": 2}, {"seed": 1})  # no rule run of 2 laps
    rep = tmp_path / "report"
    assert main(["report", str(rule), str(tiny_run), str(tiny_eval), str(tmp_path / "rule_slow"),
                 str(tmp_path / "two_laps"), "--out", str(rep)]) == 0
    for f in ("training_return.png", "training_return_wall.png", "training_rules.png", "test_metrics.png"):
        assert (rep / f).stat().st_size > 0, f
    text = (rep / "results.md").read_text()
    assert f"robustness over time in {tiny_eval}" in text  # a learned policy's test, though rule came first
    assert "training_return.png, training_rules.png: against simulation steps" in text

    per_eval = _md_table(text, "## Test on the crossroad, per evaluation")
    assert [(r["policy"], r["seed"], r["evaluation"]) for r in per_eval] == [
        ("ppo", "0", "eval"), ("ppo", "1", "two_laps"), ("rule", "–", "rule"), ("rule", "–", "rule_slow")]
    m = json.loads((tiny_eval / "metrics.json").read_text())
    learned = per_eval[0]
    assert learned["time cost / rule-based's"] == f"{m['time_cost_s'] / (1.5 * rule_t):.2f}"
    assert learned["accepted lane changes / lap"] == f"{m['commands']['accepted']:.1f}"  # 1 lap
    assert learned["collisions"] == str(m["collisions"]) and learned["laps"] == "1"
    assert per_eval[1]["time cost / rule-based's"] == "–"
    assert per_eval[1]["accepted lane changes / lap"] == f"{m['commands']['accepted'] / 2:.1f}"
    assert [r["time cost / rule-based's"] for r in per_eval[2:]] == [f"{1 / 1.5:.2f}", f"{2 / 1.5:.2f}"]
    mean = _md_table(text, "## Test on the crossroad (mean ± std over seeds; min in brackets)")
    assert [r["policy"] for r in mean] == ["ppo", "rule"]
    assert mean[1]["time cost / rule-based's"] == f"{1.0:.2f} ± {0.5 / 1.5:.2f}"
    assert "accepted lane changes / lap" in mean[0]

    summary = json.loads((tiny_run / "summary.json").read_text())
    (wall,) = _md_table(text, "## Training wall time (per run; processes: the trainer and its worker processes, "
                              "from summary.json)")
    last = (tiny_run / "metrics.csv").read_text().splitlines()
    wall_s = float(dict(zip(last[0].split(","), last[-1].split(",")))["wall_s"])
    assert wall == {"algorithm": "ppo", "variant": "tprl", "seed": "0", "epochs": "1",
                    "simulation steps": str(summary["sim_steps"]), "wall time [min]": f"{wall_s / 60:.1f}",
                    "processes": str(summary["processes"]), "run": "run"}

    # a run from before sim_steps and wall_s were logged (and summary.json written): every curve per epoch
    old = tmp_path / "old_run"
    old.mkdir()
    (old / "config.toml").write_text((tiny_run / "config.toml").read_text())
    import csv

    with (tiny_run / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    with (old / "metrics.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, [c for c in rows[0] if c not in ("sim_steps", "wall_s")], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    rep_old = tmp_path / "report_old"
    assert main(["report", str(tiny_run), str(old), "--out", str(rep_old)]) == 0
    assert (rep_old / "training_return.png").is_file() and (rep_old / "training_rules.png").is_file()
    assert not (rep_old / "training_return_wall.png").exists()
    text = (rep_old / "results.md").read_text()
    assert ("training_return.png, training_rules.png: per epoch (a run without sim_steps); "
            "no training_return_wall.png (a run without wall_s)") in text
    runs = _md_table(text, "## Training wall time (per run; processes: the trainer and its worker processes, "
                           "from summary.json)")
    assert [(r["run"], r["wall time [min]"], r["processes"]) for r in runs] == [
        ("old_run", "–", "–"), ("run", f"{wall_s / 60:.1f}", str(summary["processes"]))]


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
