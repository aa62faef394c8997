"""`tprl soak`: many randomised episodes of a policy on a scenario, checked for collisions, off-road steps and
teleports; exit 1 when anything unsafe happened."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tprl_sumo.cli.argtypes import int_at_least, positive_float, seed
from tprl_sumo.cli.output import print_json

__all__ = ["register"]


def cmd_soak(args: argparse.Namespace) -> int:
    from tprl_sumo.evaluation.soak import SoakWorkerError, soak

    try:
        res = soak(args.scenario, args.out, episodes=args.episodes, seed=args.seed, policy=args.policy,
                   workers=args.workers, laps=args.laps, progress=not args.json and not args.no_progress,
                   ray_address=args.ray, cpus_per_job=args.cpus_per_job)
    except SoakWorkerError as exc:
        print(f"tprl: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print_json({k: v for k, v in res.items() if k != "episodes"})
    else:
        t = res["totals"]
        print(f"soak {res['config']['scenario']} with {res['config']['policy']}: {res['episodes_done']} episodes "
              f"(seed {res['config']['seed']}), {res['episodes_unsafe']} unsafe; episode wall time "
              f"{res['episode_wall_time_s']:.1f} s")
        for k in ("collisions", "fcd_collisions", "sumo_collisions", "offroad_steps", "teleports",
                  "errors", "emergency_brakes", "sumo_offnet_steps", "laps_completed", "sim_steps"):
            print(f"  {k:<24} {t[k] if t[k] is not None else 'not reported'}")
        for e in res["unsafe_episodes"]:
            how = e["replay"] or f"error {e['error']}; rerun: {e['rerun']}"
            print(f"  unsafe episode {e['episode']} (seed {e['seed']}): {', '.join(e['unsafe'])}; {how}")
        for e in res["incomplete_episodes"]:
            print(f"  incomplete episode {e['episode']} (seed {e['seed']}): {e['laps_completed']} of "
                  f"{e['laps_expected']} laps before max_time (not unsafe)")
        print(f"results: {Path(args.out) / 'soak.json'}")
    return 1 if res["episodes_unsafe"] else 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `soak` to the `tprl` subparsers."""
    p = sub.add_parser("soak", help="many randomised episodes of a policy, checked for anything unsafe")
    p.add_argument("scenario", help="a scenario file or a built-in scenario name; its [randomize] ranges are drawn")
    p.add_argument("--episodes", type=int_at_least(1), required=True, help="number of episodes")
    p.add_argument("--seed", type=seed, required=True, help="soak seed: episode k is drawn from (seed, k)")
    p.add_argument("--out", type=Path, required=True, help="soak directory (re-run the same command to resume)")
    p.add_argument("--policy", default="rule", help="rule (default), keep, sumo, or a training run directory")
    p.add_argument("--workers", type=int_at_least(1), default=None,
                   help="parallel processes, one SUMO each (default 1; with --ray: the cluster's CPUs / "
                        "--cpus-per-job)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the episodes as Ray tasks: auto (the running cluster), local "
                   "(start one here) or HOST:PORT; --out must be on a file system every node sees")
    p.add_argument("--cpus-per-job", type=positive_float, default=None, dest="cpus_per_job",
                   help="CPUs Ray reserves per task (default 1; only with --ray)")
    p.add_argument("--laps", type=int_at_least(1), default=None, help="ego laps per episode (default: the scenario's)")
    p.add_argument("--json", action="store_true", help="print soak.json without the per-episode list")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_soak)
