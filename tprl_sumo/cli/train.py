"""`tprl train`: argument parsing on top of `TrainConfig`; the work is in the library (`tprl_sumo.agents`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.config import ALGOS, TrainConfig, load_config, parse_value
from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.errors import UserError
from tprl_sumo.layout import RunDir

__all__ = ["register", "config_from_args", "parse_set", "cmd_train"]

#: flag -> dotted config key
FLAG_KEYS = {
    "scenario": "env.scenario",
    "algo": "run.algo",
    "variant": "env.variant",
    "seed": "run.seed",
    "epochs": "run.epochs",
    "steps_per_epoch": "run.steps_per_epoch",
    "workers": "env.workers",
    "collectors": "run.collectors",
    "ray": "run.ray",
    "max_episode_time": "env.max_episode_time",
}


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `train` to a subparsers object of the `tprl` parser."""
    p = subparsers.add_parser(
        "train", help="train a PPO / Double DQN lane-change policy",
        description="Train a high-level lane-change policy with TorchRL. Config precedence: defaults < --config "
                    "FILE < flags and --set. Every key: docs/training.md.")
    p.add_argument("--scenario", help="scenario TOML or built-in name (env.scenario; default oval_train)")
    p.add_argument("--algo", choices=ALGOS, help="learning algorithm (run.algo; default ppo)")
    p.add_argument("--variant", choices=VARIANTS, help="time-period variant (env.variant; default tprl)")
    p.add_argument("--seed", type=int, help="seed of Python, NumPy, torch and the env (run.seed; default 0)")
    p.add_argument("--out", required=True, type=Path, help="run directory (new or empty, or with --resume)")
    p.add_argument("--epochs", type=int, help="number of epochs (run.epochs; default 50)")
    p.add_argument("--steps-per-epoch", type=int, dest="steps_per_epoch",
                   help="SIMULATION steps per epoch (run.steps_per_epoch; default 20000)")
    p.add_argument("--workers", type=int, help="env worker processes, one SUMO each (env.workers; default 1)")
    p.add_argument("--collectors", type=int, help="rollout workers, each with its own SUMO; the epoch's steps are "
                   "split between them (run.collectors; default 0: collect in this process)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the rollout workers as Ray actors: auto (the running "
                   "cluster), local (start one here) or HOST:PORT (run.ray; needs --collectors)")
    p.add_argument("--max-episode-time", type=float, dest="max_episode_time",
                   help="[s] shorter episodes than the scenario's max_time (env.max_episode_time)")
    p.add_argument("--config", help="TOML file with [run] [env] [ppo] [ddqn] tables, or a built-in preset: paper "
                   "(the paper's setup) | tuned (docs/results.md)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="any config key, TOML value syntax (e.g. --set ppo.clip=0.1 --set ppo.hidden=[64,64])")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint (its config.toml is the base)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (run.progress = false)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=cmd_train)
    return p


def parse_set(items: list[str]) -> dict[str, Any]:
    """`--set SECTION.KEY=VALUE` items as `{dotted key: value}`."""
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UserError(f"--set {item!r}: expected SECTION.KEY=VALUE (e.g. ppo.clip=0.1)")
        out[key.strip()] = parse_value(value.strip())
    return out


def config_from_args(args: argparse.Namespace, flag_keys: dict[str, str] = FLAG_KEYS) -> TrainConfig:
    """Resolve the config: base (defaults, or the run's config.toml on --resume) < --config < flags < --set.

    `flag_keys`: which attributes of `args` are config keys (`tprl sweep` has fewer: its --workers are trials)."""
    base = TrainConfig()
    resume = getattr(args, "resume", False)
    if resume:
        saved = RunDir(args.out).config
        if not saved.is_file():
            raise UserError(f"--resume: {args.out} holds no config.toml (not a `tprl train` run directory)")
        base = load_config(saved)
    if args.config is not None:
        base = load_config(args.config, base)
    pairs: dict[str, Any] = {}
    for flag, key in flag_keys.items():
        v = getattr(args, flag)
        if v is not None:
            pairs[key] = v
    if args.no_progress:
        pairs["run.progress"] = False
    pairs.update(parse_set(args.set))
    cfg = base.with_overrides(pairs, source="command line") if pairs else base.validate()
    if not resume or "env.scenario" in pairs:
        cfg = cfg.with_overrides({"env.scenario": str(scenario_mod.resolve_path(cfg.env.scenario).resolve())})
    return cfg


def cmd_train(args: argparse.Namespace) -> int:
    from tprl_sumo.agents import train

    cfg = config_from_args(args)
    if args.print_config:
        print(cfg.to_toml(), end="")
        return 0
    try:
        summary = train(cfg, args.out, resume=args.resume)
    except KeyboardInterrupt:
        print(f"tprl train: interrupted; the last finished epoch is in {RunDir(args.out).latest}; "
              f"continue with: tprl train --out {args.out} --resume", file=sys.stderr)
        return 130
    last = summary.get("last", {})
    print(f"trained {summary['epochs']} epochs ({summary['sim_steps']} sim steps) into {summary['run_dir']}; "
          f"last mean episode return {last.get('ep_return') or '-'}; policy: {summary['policy']}")
    return 0
