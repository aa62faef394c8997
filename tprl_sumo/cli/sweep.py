"""`tprl sweep`: a hyperparameter search over `tprl train` runs (Optuna, SQLite, pruning); the work is in
`tprl_sumo.evaluation.sweep`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tprl_sumo.agents.config import ALGOS
from tprl_sumo.cli.argtypes import int_at_least, positive_float, seed
from tprl_sumo.cli.train import FLAG_KEYS, config_from_args, parse_set
from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.errors import UserError
from tprl_sumo.scenario import TEST_SCENARIO

__all__ = ["register", "cmd_sweep"]

#: the `tprl train` flags a sweep shares (its --workers are parallel trials; a trial runs in one process)
SWEEP_FLAG_KEYS = {k: v for k, v in FLAG_KEYS.items() if k not in ("workers", "collectors", "ray")}

DESCRIPTION = """\
Search training hyperparameters with Optuna. A trial is one `tprl train` run (in DIR/trials/<n>/, its own
process) of the base config (defaults < --config < flags and --set) with the trial's parameters from the
search space (built-in per algo, or --space FILE). The study is a SQLite database, DIR/study.db: running the
same command again continues it (finished trials are kept; a trial that was running when the sweep was killed
is failed and queued again); a DIR made with other settings is refused (exit 2).

Objective (maximised; --direction minimize for costs): --objective train (default) = the mean of metrics.csv's
--metric column over the trial's last --last epochs; --objective eval = a greedy evaluation of the final policy
on --eval-scenario after training, scored: -time_cost/time_cost(rule baseline) - 5 * sum(max(0, 0.95 -
compliance) per rule) - 2 * collisions - 2 * [off-road] - 0.1 * emergency brakes per lap. Either way trials are
pruned on the running training objective (a MedianPruner: after --prune-startup complete trials, from epoch
--prune-warmup on, a trial below the median of the others at the same epoch stops there, its run dir intact).

Proposals: TPE seeded from (--seed, k) for the k-th proposal, so the same command proposes the same trials
(with --workers 1, also across a kill); every trial trains with run.seed = --seed, so trials differ only in
their parameters.

Writes DIR/best.toml (the best trial's full config: tprl train --config DIR/best.toml --out RUN),
DIR/importance.json (Optuna's parameter importances) and DIR/summary.json. Details: docs/training.md,
"Hyperparameter search"."""


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `sweep` to a subparsers object of the `tprl` parser."""
    p = subparsers.add_parser("sweep", help="hyperparameter search over training runs (Optuna; resumable)",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", required=True, type=Path, metavar="DIR",
                   help="study directory (new, or the same sweep's to continue it)")
    p.add_argument("--trials", required=True, type=int_at_least(1), metavar="N",
                   help="trials to reach in total (complete, pruned or with an undefined objective; re-queued "
                        "ones do not count; a re-run with a larger N adds trials)")
    p.add_argument("--scenario", help="training scenario (env.scenario; default oval_train)")
    p.add_argument("--algo", choices=ALGOS, help="learning algorithm (run.algo; default ppo)")
    p.add_argument("--variant", choices=VARIANTS, help="time-period variant (env.variant; default tprl)")
    p.add_argument("--seed", type=seed, help="every trial's run.seed, and the sampler's seed (default 0)")
    p.add_argument("--epochs", type=int, help="epochs per trial (run.epochs; default 50)")
    p.add_argument("--steps-per-epoch", type=int, dest="steps_per_epoch",
                   help="SIMULATION steps per epoch (run.steps_per_epoch; default 20000)")
    p.add_argument("--max-episode-time", type=float, dest="max_episode_time",
                   help="[s] shorter episodes than the scenario's max_time (env.max_episode_time)")
    p.add_argument("--config", type=Path, help="TOML file with [run] [env] [ppo] [ddqn] tables: the base config")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a fixed config key of every trial, TOML value syntax (as tprl train)")
    p.add_argument("--space", type=Path, metavar="FILE",
                   help='search space TOML: "ppo.policy_lr" = {low = 1e-4, high = 3e-3, log = true}, '
                        '"ppo.activation" = {choices = ["tanh", "relu"]}, ints with int = true '
                        "(default: the built-in space of --algo, docs/training.md)")
    p.add_argument("--objective", choices=["train", "eval"], default="train",
                   help="train: a training metric (default); eval: a test evaluation after training")
    p.add_argument("--metric", default="step_reward_per_ksim",
                   help="metrics.csv column of the train objective and of pruning (default step_reward_per_ksim: "
                        "the env's per-step reward per 1000 sim steps, comparable across variants)")
    p.add_argument("--last", type=int_at_least(1), default=3, metavar="K",
                   help="the train objective averages the last K epochs (default 3; all if fewer)")
    p.add_argument("--direction", choices=["maximize", "minimize"], default="maximize")
    p.add_argument("--eval-scenario", default=TEST_SCENARIO, dest="eval_scenario",
                   help=f"--objective eval: the test scenario (default {TEST_SCENARIO})")
    p.add_argument("--eval-laps", type=int_at_least(1), default=2, dest="eval_laps",
                   help="--objective eval: ego laps of each evaluation (default 2)")
    p.add_argument("--eval-actions", choices=["greedy", "sample"], default="greedy", dest="eval_actions",
                   help="--objective eval: greedy = argmax (default); sample = as in training, seeded by --seed")
    p.add_argument("--pruner", choices=["median", "none"], default="median",
                   help="median (default): stop trials below the median of the complete ones; none: never prune")
    p.add_argument("--prune-warmup", type=int_at_least(1), default=None, dest="prune_warmup", metavar="EPOCHS",
                   help="first epoch at which a trial may be pruned (default: K of --last)")
    p.add_argument("--prune-startup", type=int_at_least(0), default=5, dest="prune_startup", metavar="TRIALS",
                   help="complete trials before any pruning (default 5)")
    p.add_argument("--workers", type=int_at_least(1), default=None, metavar="W",
                   help="trials at once, each its own process with one SUMO (default 1; with --ray: the "
                        "cluster's CPUs / --cpus-per-trial)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the trials as Ray tasks: auto (the running cluster), local "
                   "(start one here) or HOST:PORT; DIR must be on a file system every node sees")
    p.add_argument("--cpus-per-trial", type=positive_float, default=1.0, dest="cpus_per_trial",
                   help="CPUs Ray reserves per trial (default 1)")
    p.add_argument("--no-progress", action="store_true", dest="no_bar", help="no progress bar over the trials")
    p.set_defaults(func=cmd_sweep)
    return p


def cmd_sweep(args: argparse.Namespace) -> int:
    from tprl_sumo.evaluation.sweep import SweepError, sweep
    from tprl_sumo.evaluation.sweep_space import load_space

    base = config_from_args(argparse.Namespace(**vars(args), no_progress=False), SWEEP_FLAG_KEYS)
    space = load_space(args.space, base) if args.space is not None else None
    if space is not None:
        both = sorted(set(space) & set(parse_set(args.set)))
        if both:
            raise UserError(f"--set {', '.join(both)}: also searched in --space {args.space}; drop one of them")
    try:
        res = sweep(base, args.study, args.trials, space=space, objective=args.objective, metric=args.metric,
                    last=args.last, direction=args.direction, eval_scenario=args.eval_scenario,
                    eval_laps=args.eval_laps, eval_actions=args.eval_actions, pruner=args.pruner,
                    prune_warmup=args.prune_warmup, prune_startup=args.prune_startup, workers=args.workers,
                    ray_address=args.ray, cpus_per_trial=args.cpus_per_trial, progress=not args.no_bar)
    except SweepError as exc:
        print(f"tprl: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"tprl sweep: interrupted; the running trials are queued again; continue with the same command "
              f"(study {args.study})", file=sys.stderr)
        return 130
    _print_summary(res)
    return 0


def _print_summary(res: dict) -> None:
    s = res["states"]
    print(f"sweep {res['study']}: {res['counted']}/{res['trials']} trials ({s['complete']} complete, {s['pruned']} "
          f"pruned, {s['fail']} failed or re-queued) in {res['wall_s']:.0f} s")
    best = res["best"]
    if best is None:
        print("no complete trial yet: no best config")
        return
    print(f"best trial: {best['number']} (value {best['value']:.6g}; run dir {best['dir']})")
    for k, v in best["params"].items():
        print(f"  {k} = {v!r}")
    if res["importance"]:
        print("parameter importance (Optuna, PED-ANOVA" + (f"; {res['importance_note']}" if res["importance_note"]
                                                           else "") + "):")
        for k, v in res["importance"].items():
            print(f"  {k:<28} {v:.3f}")
    else:
        print(f"parameter importance: none ({res['importance_note']})")
    print(f"best config: {res['best_toml']}")
    print(f"train with it: tprl train --config {res['best_toml']} --out RUN_DIR [--epochs E]")
