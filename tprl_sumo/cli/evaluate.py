"""`tprl evaluate`, `tprl report`, `tprl reproduce`: test frozen policies, summarise runs, the paper's comparison."""

from __future__ import annotations

import argparse
from pathlib import Path

from tprl_sumo.agents.config import ALGOS
from tprl_sumo.cli.argtypes import int_at_least, seed
from tprl_sumo.cli.output import print_json
from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.scenario import TEST_SCENARIO, TRAIN_SCENARIO

__all__ = ["register"]


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tprl_sumo.evaluation.evaluate import evaluate

    metrics = evaluate(args.policy, args.scenario, args.out, laps=args.laps, seed=args.seed,
                       progress=not args.json, actions=args.actions)
    if args.json:
        print_json(metrics)
    else:
        comp = ", ".join(f"{k} {v:.3f}" for k, v in metrics["rule_compliance"].items())
        print(f"evaluated {args.policy} on {args.scenario}: compliance {comp}; emergency brakes "
              f"{metrics['emergency_brakes']} ({metrics['emergency_brake_rate']:.2f}/lap); time cost "
              f"{metrics['time_cost_s']:.1f} s; collisions {metrics['collisions']}; laps {metrics['laps_completed']}; "
              f"commands {metrics['commands']}")
        rob = ", ".join(f"{k} mean {v['mean']:.3g} min {v['min']:.3g}"
                        for k, v in metrics.get("rule_robustness", {}).items() if v is not None)
        if rob:
            print(f"robustness (each rule in its unit, docs/rules.md): {rob}")
        print(f"written: {args.out}/metrics.json, trace.csv, events.json, plans.json, eval.json, recording/")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from tprl_sumo.evaluation.report import report

    res = report(args.dirs, args.out)
    print(f"report from {res['runs']} training runs and {res['evaluations']} evaluations:")
    for w in res["written"]:
        print(f"  {w}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from tprl_sumo.evaluation.reproduce import reproduce

    res = reproduce(args.budget, args.out, workers=args.workers, algos=args.algos, variants=args.variants,
                    train_scenario=args.train_scenario, epochs=args.epochs, ray_address=args.ray,
                    cpus_per_job=args.cpus_per_job)
    print(f"reproduction ({args.budget}): {res['finished']}/{res['jobs']} jobs done in {res['wall_s']:.0f} s; "
          f"report in {Path(args.out) / 'report'}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `evaluate`, `report` and `reproduce` to the `tprl` subparsers."""
    ev = sub.add_parser("evaluate", help="test a frozen policy (run dir, checkpoint, rule, keep, sumo)")
    ev.add_argument("policy", help="a training run directory, a checkpoint file, or rule / keep / sumo")
    ev.add_argument("--scenario", default=TEST_SCENARIO, help="scenario TOML or built-in name")
    ev.add_argument("--out", type=Path, required=True, help="new directory for metrics, trace and recording")
    ev.add_argument("--laps", type=int, default=10, help="ego laps to drive")
    ev.add_argument("--seed", type=seed, default=None)
    ev.add_argument("--actions", choices=["greedy", "sample"], default="greedy",
                    help="learned policies: greedy = argmax (default); sample = draw commands as in training "
                         "(PPO from its distribution, DDQN epsilon-greedy at eps_end), seeded by --seed")
    ev.add_argument("--json", action="store_true", help="print metrics.json")
    ev.set_defaults(func=cmd_evaluate)

    rp = sub.add_parser("report", help="figures and a markdown table from training runs and evaluations")
    rp.add_argument("dirs", nargs="+", help="training run and/or evaluation directories (or folders of them)")
    rp.add_argument("--out", type=Path, required=True)
    rp.set_defaults(func=cmd_report)

    rr = sub.add_parser("reproduce", help="the paper's comparison: train x evaluate x report (resumable)")
    rr.add_argument("--budget", choices=["tiny", "small", "paper"], default="small",
                    help="small: <= 2 h on 2 cores; paper: the paper's training length; tiny: a smoke run")
    rr.add_argument("--out", type=Path, required=True)
    rr.add_argument("--workers", type=int_at_least(1), default=None,
                    help="parallel jobs (default: the number of cores)")
    rr.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS),
                    help="a part of the comparison: these algorithms only")
    rr.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS), help="these variants only")
    rr.add_argument("--train-scenario", default=None,
                    help=f"train on this scenario instead of {TRAIN_SCENARIO} (e.g. oval_train_progress)")
    rr.add_argument("--epochs", type=int_at_least(1), default=None, help="override the budget's epochs")
    rr.add_argument("--ray", metavar="ADDRESS", help="run every job as a Ray task on a cluster: auto (the running "
                    "one), local (start one here) or HOST:PORT; --out must be on a file system every node sees")
    rr.add_argument("--cpus-per-job", type=float, default=1.0, dest="cpus_per_job",
                    help="CPUs Ray reserves per job (default 1)")
    rr.set_defaults(func=cmd_reproduce)
