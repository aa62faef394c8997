"""`tprl train` (and `tprl bench train`): argument parsing on top of `TrainConfig`; the work is in the library.

`register(subparsers)` adds `train` to the top-level `tprl` parser; `register_bench(bench_subparsers)` adds
`train` under `tprl bench`. Both set `func(args) -> int`; `UserError` is the caller's exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tprl_sumo.agents.config import ALGOS, VARIANTS, TrainConfig, load_config, parse_value
from tprl_sumo.errors import UserError, exit_status

__all__ = ["register", "register_bench", "config_from_args", "resolve_scenario_path", "cmd_train", "cmd_bench_train",
           "main"]

#: flag -> dotted config key
FLAG_KEYS = {
    "scenario": "env.scenario",
    "algo": "run.algo",
    "variant": "env.variant",
    "seed": "run.seed",
    "epochs": "run.epochs",
    "steps_per_epoch": "run.steps_per_epoch",
    "workers": "env.workers",
    "max_episode_time": "env.max_episode_time",
}


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `train` to a subparsers object of the `tprl` parser."""
    p = subparsers.add_parser(
        "train", help="train a PPO / Double DQN lane-change policy",
        description="Train a high-level lane-change policy with TorchRL. Config precedence: defaults < --config "
                    "FILE < flags and --set. Every key: docs/training.md.")
    p.add_argument("--scenario", help="scenario TOML (env.scenario; default scenarios/oval_train.toml)")
    p.add_argument("--algo", choices=ALGOS, help="learning algorithm (run.algo; default ppo)")
    p.add_argument("--variant", choices=VARIANTS, help="time-period variant (env.variant; default tprl)")
    p.add_argument("--seed", type=int, help="seed of Python, NumPy, torch and the env (run.seed; default 0)")
    p.add_argument("--out", required=True, type=Path, help="run directory (new or empty, or with --resume)")
    p.add_argument("--epochs", type=int, help="number of epochs (run.epochs; default 50)")
    p.add_argument("--steps-per-epoch", type=int, dest="steps_per_epoch",
                   help="SIMULATION steps per epoch (run.steps_per_epoch; default 20000)")
    p.add_argument("--workers", type=int, help="env worker processes, one SUMO each (env.workers; default 1)")
    p.add_argument("--max-episode-time", type=float, dest="max_episode_time",
                   help="[s] shorter episodes than the scenario's max_time (env.max_episode_time)")
    p.add_argument("--config", type=Path, help="TOML file with [run] [env] [ppo] [ddqn] tables")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="any config key, TOML value syntax (e.g. --set ppo.clip=0.1 --set ppo.hidden=[64,64])")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint (its config.toml is the base)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (run.progress = false)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=cmd_train)
    return p


def register_bench(bench_subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `train` to the subparsers of `tprl bench`."""
    p = bench_subparsers.add_parser(
        "train", help="time one PPO epoch of the oval TPRL setup (collection vs update)")
    p.add_argument("--scenario", default="scenarios/oval_train.toml")
    p.add_argument("--variant", default="tprl", choices=VARIANTS)
    p.add_argument("--steps-per-epoch", type=int, default=20000, dest="steps_per_epoch")
    p.add_argument("--epochs", type=int, default=2, help="epochs timed (numbers are per epoch, mean)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench_train)
    return p


def _parse_set(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UserError(f"--set {item!r}: expected SECTION.KEY=VALUE (e.g. ppo.clip=0.1)")
        out[key.strip()] = parse_value(value.strip())
    return out


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Resolve the config: base (defaults, or the run's config.toml on --resume) < --config < flags < --set."""
    base = TrainConfig()
    if args.resume:
        saved = args.out / "config.toml"
        if not saved.is_file():
            raise UserError(f"--resume: {args.out} holds no config.toml (not a `tprl train` run directory)")
        base = load_config(saved)
    if args.config is not None:
        base = load_config(args.config, base)
    pairs: dict[str, Any] = {}
    for flag, key in FLAG_KEYS.items():
        v = getattr(args, flag)
        if v is not None:
            pairs[key] = v
    if args.no_progress:
        pairs["run.progress"] = False
    pairs.update(_parse_set(args.set))
    cfg = base.with_overrides(pairs, source="command line") if pairs else base.validate()
    if not args.resume or "env.scenario" in pairs:
        cfg = cfg.with_overrides({"env.scenario": str(resolve_scenario_path(cfg.env.scenario))})
    return cfg


def resolve_scenario_path(text: str) -> Path:
    """Absolute scenario path: as given from the working directory, else relative to the repository (so the
    default `scenarios/oval_train.toml` works from anywhere)."""
    from tprl_sumo.scenario import SCENARIOS_DIR

    p = Path(text)
    if not p.is_absolute() and not p.exists() and (SCENARIOS_DIR.parent / p).exists():
        p = SCENARIOS_DIR.parent / p
    return p.resolve()


def cmd_train(args: argparse.Namespace) -> int:
    from tprl_sumo.agents.run import train

    cfg = config_from_args(args)
    if args.print_config:
        print(cfg.to_toml(), end="")
        return 0
    try:
        summary = train(cfg, args.out, resume=args.resume)
    except KeyboardInterrupt:
        print(f"tprl train: interrupted; the last finished epoch is in {args.out / 'checkpoints' / 'latest.pt'}; "
              f"continue with: tprl train --out {args.out} --resume", file=sys.stderr)
        return 130
    last = summary.get("last", {})
    print(f"trained {summary['epochs']} epochs ({summary['sim_steps']} sim steps) into {summary['run_dir']}; "
          f"last mean episode return {last.get('ep_return') or '-'}; policy: {summary['policy']}")
    return 0


def cmd_bench_train(args: argparse.Namespace) -> int:
    from tprl_sumo.agents.bench import bench_train, format_bench

    res = bench_train(scenario=args.scenario, variant=args.variant, steps_per_epoch=args.steps_per_epoch,
                      epochs=args.epochs, workers=args.workers, seed=args.seed)
    print(json.dumps(res) if args.json else format_bench(res))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m tprl_sumo.agents.cli train ...` (the same as `tprl train` once wired): exit 2 on UserError,
    130 on Ctrl-C."""
    parser = argparse.ArgumentParser(prog="tprl", description="tprl training commands")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    register(sub)
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    bench_sub.required = True
    register_bench(bench_sub)
    args = parser.parse_args(argv)
    return exit_status(args.func, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
