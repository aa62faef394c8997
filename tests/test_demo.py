"""`tprl demo` end to end on a tiny budget: every artefact it promises, a closing summary, and a resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tprl_sumo.cli import main
from tprl_sumo.demo import DemoConfig, run_demo
from tprl_sumo.layout import read_toml


@pytest.mark.slow
def test_demo_writes_every_artefact_and_resumes(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    res = run_demo(DemoConfig(out=out, epochs=1, steps_per_epoch=1200, eval_laps=1))
    text = capsys.readouterr().out
    for rel in ("run/policy.pt", "run/metrics.csv", "eval/metrics.json", "eval_rule/metrics.json",
                "report/training_return.png", "report/test_metrics.png", "report/results.md", "replay"):
        assert (out / rel).exists(), rel
    assert any((out / "replay").iterdir())
    m = json.loads((out / "eval" / "metrics.json").read_text())
    assert m["laps_completed"] == 1 and res["out"] == str(out)
    assert "report/" in text and "replay" in text  # the closing summary says what each file is
    ratio = m["time_cost_s"] / json.loads((out / "eval_rule" / "metrics.json").read_text())["time_cost_s"]
    assert f"time cost, trained / rule-based: {ratio:.2f}" in text  # and how the agent compares
    cfg = read_toml(out / "run" / "config.toml")  # the tuned preset, for fewer epochs
    assert (cfg["run"]["algo"], cfg["env"]["randomize"], cfg["run"]["epochs"]) == ("ddqn", True, 1)

    run_demo(DemoConfig(out=out, epochs=1, steps_per_epoch=1200, eval_laps=1))  # resume: nothing trains again
    assert "(already trained)" in capsys.readouterr().out

    assert main(["demo", "--out", str(out), "--epochs", "2"]) == 2  # another demo's directory: refused, kept
    assert "holds a demo with other settings (epochs, eval_laps, steps_per_epoch)" in capsys.readouterr().err
    assert (out / "run" / "policy.pt").is_file()

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x").write_text("keep")
    assert main(["demo", "--out", str(foreign)]) == 2
    assert (foreign / "x").read_text() == "keep"
