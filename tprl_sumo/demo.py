"""`tprl demo`: the main job on defaults, in minutes.

1. a short TPRL training on the oval with the `tuned` preset (docs/results.md: Double DQN, a progress reward,
   randomised episodes with up to three slow targets), with a progress bar,
2. its greedy evaluation on the crossroad, beside the rule-based reference,
3. the report (figures + table),
4. a sumo-gui replay bundle of the evaluation,
then a summary of what each file is and how the trained agent compares (its time cost over the rule-based
policy's). Everything goes to ./tprl-demo/ (or --out). Running it again continues:
finished steps are kept, an interrupted training resumes.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tprl_sumo.errors import UserError
from tprl_sumo.layout import EpisodeDir, RunDir, read_json
from tprl_sumo.scenario import TEST_SCENARIO

__all__ = ["DemoConfig", "run_demo"]


@dataclass(frozen=True)
class DemoConfig:
    out: Path = Path("tprl-demo")
    preset: str = "tuned"  # training config: a built-in preset (tprl_sumo/data/configs) or a TOML file
    train_scenario: str | None = None  # None = the preset's
    test_scenario: str = TEST_SCENARIO
    epochs: int = 30  # the preset's epsilon schedule ends after 15
    steps_per_epoch: int = 20000  # simulation steps (the paper's epoch)
    eval_laps: int = 2
    seed: int = 0


def _step(title: str) -> float:
    print(f"\n== {title}", flush=True)
    return time.perf_counter()


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run (or continue) the demo; returns the paths written."""
    from tprl_sumo.agents import train
    from tprl_sumo.agents.config import load_config
    from tprl_sumo.evaluation.evaluate import evaluate
    from tprl_sumo.evaluation.report import report

    out = cfg.out
    marker = out / "demo.json"
    if out.exists() and any(out.iterdir()) and not marker.is_file():
        raise UserError(f"--out {out}: directory exists and is not a tprl demo; choose another with --out")
    settings = {k: str(v) for k, v in cfg.__dict__.items()}
    if marker.is_file():  # continuing: only the same demo (an older version's demo trained another preset)
        prev = read_json(marker)
        diff = sorted(k for k in settings.keys() | prev.keys() if prev.get(k) != settings.get(k))
        if diff:
            raise UserError(f"--out {out}: holds a demo with other settings ({', '.join(diff)}); choose another "
                            "--out, or remove it to start again")
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(settings, indent=1))
    run_dir, ev_dir, ref_dir = out / "run", out / "eval", out / "eval_rule"
    rep_dir, bundle = out / "report", out / "replay"

    base = load_config(cfg.preset)
    over = {"run.seed": cfg.seed, "run.epochs": cfg.epochs, "run.steps_per_epoch": cfg.steps_per_epoch}
    if cfg.train_scenario is not None:
        over["env.scenario"] = cfg.train_scenario
    config = base.with_overrides(over)
    t = _step(f"1/4 training {config.run.algo.upper()} {config.env.variant} ({cfg.preset} preset) on "
              f"{config.env.scenario}: {cfg.epochs} epochs x {cfg.steps_per_epoch} simulation steps")
    run = RunDir(run_dir)
    resume = run.latest.is_file()
    if not run.is_finished(cfg.epochs):
        summary = train(config, run_dir, resume=resume)
        print(f"   trained {summary.get('epochs', cfg.epochs)} epochs in {time.perf_counter() - t:.0f} s")
    else:
        print("   (already trained)")

    t = _step(f"2/4 evaluating it on the crossroad ({cfg.eval_laps} laps), and the rule-based reference")
    results = {}
    for policy, d in ((str(run_dir), ev_dir), ("rule", ref_dir)):
        if not EpisodeDir(d).metrics.is_file():
            evaluate(policy, cfg.test_scenario, d, laps=cfg.eval_laps, seed=cfg.seed)
        results[d.name] = read_json(EpisodeDir(d).metrics)
    print(f"   done in {time.perf_counter() - t:.0f} s")

    _step("3/4 report")
    rep = report([str(run_dir), str(ev_dir), str(ref_dir)], rep_dir)

    _step("4/4 replay bundle of the evaluation")
    from tprl_sumo.replay import export_bundle

    if not (bundle / "replay.sumocfg").is_file():
        export_bundle(ev_dir, bundle)

    print("\n" + _summary(out, results, rep))
    return {"out": str(out), "metrics": results, "report": rep}


def _summary(out: Path, results: dict[str, dict], rep: dict) -> str:
    def line(name: str) -> str:
        m = results[name]
        comp = ", ".join(f"{k} {v:.3f}" for k, v in m["rule_compliance"].items())
        return (f"compliance {comp}; emergency brakes {m['emergency_brakes']}; time cost {m['time_cost_s']:.0f} s; "
                f"laps {m['laps_completed']}; lane changes {m['commands']['accepted']}; "
                f"collisions {m['collisions']}")

    ratio = results["eval"]["time_cost_s"] / results["eval_rule"]["time_cost_s"]

    return "\n".join([
        f"tprl demo finished. In {out}/:",
        "  run/                 the training run: config.toml, metrics.csv (one row per epoch), checkpoints/, "
        "policy.pt",
        "  eval/                the trained policy on the crossroad: metrics.json, trace.csv (every step: labels,",
        "                       rule verdicts, commands, emergency brakes), events.json, recording/",
        "  eval_rule/           the same for the rule-based reference policy",
        "  report/              training_return.png, training_return_wall.png, training_rules.png, "
        "test_metrics.png, results.md",
        f"  replay/              sumo-gui bundle: `tprl replay play {out}/replay` (under xvfb-run without a "
        f"display),",
        f"                       or `python {out}/replay/play.py`; a video: `tprl replay video {out}/replay "
        f"--out demo.mp4`",
        f"  trained policy:      {line('eval')}",
        f"  rule-based policy:   {line('eval_rule')}",
        f"  time cost, trained / rule-based: {ratio:.2f} (1.00 = as fast as the hand-written policy)",
        "  (a demo-length training; `tprl train --config tuned` trains the full preset, `tprl reproduce --budget "
        "paper` runs the paper's comparison)",
    ])
