"""`tprl bench sim|env|mpc|planner|rules|train|scale|export|serve`: the benchmarks behind every speed figure in
docs/performance.md and docs/bridge.md (one module each in `tprl_sumo.bench`)."""

from __future__ import annotations

import argparse
import json

from tprl_sumo.cli.argtypes import int_at_least, seed
from tprl_sumo.cli.output import emit
from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.scenario import TEST_SCENARIO, TRAIN_SCENARIO

__all__ = ["register"]


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.bench.sim import bench_sim

    emit(bench_sim(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats), args.json)
    return 0


def cmd_bench_env(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.bench.env import bench_env

    emit(bench_env(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats), args.json)
    return 0


def cmd_bench_mpc(args: argparse.Namespace) -> int:
    from tprl_sumo.bench.mpc import bench_mpc
    from tprl_sumo.planning.mpc import MPCConfig

    res = bench_mpc(seed=args.seed, config=MPCConfig(solver=args.solver))
    res["solver"] = args.solver
    if not args.verbose:
        res.pop("scenarios", None)
    emit(res, args.json)
    return 0


def cmd_bench_planner(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.bench.planner import bench_planner
    from tprl_sumo.planning.driver import corridor_for
    from tprl_sumo.sim.route import route_geometry

    corridors = {}
    for path in args.scenarios:
        sc = scenario.load(path)
        ego = sc.egos[0]
        corridors[sc.net] = corridor_for(route_geometry(str(sc.net_file), ego.route, ego.loop))
    emit(bench_planner(n=args.n, seed=args.seed, corridors=corridors), args.json)
    return 0


def cmd_bench_rules(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.bench.rules import bench_rules

    emit(bench_rules(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats), args.json)
    return 0


def cmd_bench_train(args: argparse.Namespace) -> int:
    from tprl_sumo.bench.train import bench_train, format_bench

    res = bench_train(scenario=args.scenario, variant=args.variant, steps_per_epoch=args.steps_per_epoch,
                      epochs=args.epochs, workers=args.workers, seed=args.seed, collector=args.collector)
    print(json.dumps(res) if args.json else format_bench(res))
    return 0


def cmd_bench_scale(args: argparse.Namespace) -> int:
    from tprl_sumo.bench.scale import bench_scale

    res = bench_scale(max_collectors=args.max_collectors, ray_address=args.ray, steps_per_worker=args.steps,
                      batches=args.batches, rounds=args.rounds)
    if args.json:
        print(json.dumps(res))
    else:
        for r in res["rows"]:
            print(f"{r['collectors']} collector(s): {r['sim_steps_per_s']:.0f} sim steps/s, efficiency "
                  f"{r['efficiency']:.2f} (rounds: {', '.join(f'{e:.2f}' for e in r['efficiency_rounds'])}; "
                  f"{r['nodes']})")
    return 0


def cmd_bench_export(args: argparse.Namespace) -> int:
    from tprl_sumo.bench.export import bench_export

    emit(bench_export(args.policy, batch=args.batch, calls=args.calls, repeats=args.repeats), args.json)
    return 0


def _speedup(text: str) -> str:
    if text == "free":
        return text
    try:
        ok = float(text) > 0
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected a number > 0 or 'free', got {text!r}")
    return text


def cmd_bench_serve(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.bench.serve import bench_serve

    speedup = None if args.speedup == "free" else float(args.speedup)
    res = bench_serve(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats, clients=args.clients,
                      policy=args.policy, speedup=speedup, seed=args.seed, processes=args.processes,
                      progress=not args.json)
    if args.json:
        print(json.dumps(res))
    else:
        for r in res["rows"]:
            p, o = r["plan"], r["other"]
            print(f"{r['clients']} client(s): plan steps median {p['median_ms']} ms, p99 {p['p99_ms']} ms "
                  f"({p['steps']}); other steps median {o['median_ms']} ms, p99 {o['p99_ms']} ms ({o['steps']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `bench` with its benchmarks to the `tprl` subparsers."""
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    bench_sub.required = True
    bs = bench_sub.add_parser("sim", help="bare SUMO steps/s on the oval scenario (the ceiling)")
    bs.add_argument("--scenario", default=TRAIN_SCENARIO)
    bs.add_argument("--steps", type=int, default=20000)
    bs.add_argument("--repeats", type=int, default=5)
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(func=cmd_bench_sim)
    be = bench_sub.add_parser("env", help="full stack (rule policy + planner + MPC + brake + SUMO) vs bare SUMO, "
                                          "as the World drives it and through the env")
    be.add_argument("--scenario", default=TRAIN_SCENARIO)
    be.add_argument("--steps", type=int, default=20000)
    be.add_argument("--repeats", type=int, default=3)
    be.add_argument("--json", action="store_true")
    be.set_defaults(func=cmd_bench_env)
    bm = bench_sub.add_parser("mpc", help="MPC solve time and tracking error (lane change, curve, junction turn)")
    bm.add_argument("--seed", type=seed, default=0)
    bm.add_argument("--solver", choices=("osqp", "daqp"), default="daqp",
                    help="MPCConfig.solver: the condensed QP by DAQP (default) or the sparse QP by OSQP")
    bm.add_argument("--verbose", action="store_true", help="include the per-scenario breakdown")
    bm.add_argument("--json", action="store_true")
    bm.set_defaults(func=cmd_bench_mpc)
    bp = bench_sub.add_parser("planner", help="hybrid A* on seeded random lane-change situations on both maps")
    bp.add_argument("--scenarios", nargs="+", default=[TRAIN_SCENARIO, TEST_SCENARIO],
                    help="the ego routes of these scenarios give the maps")
    bp.add_argument("-n", type=int, default=240, help="situations (cycled over the maps)")
    bp.add_argument("--seed", type=seed, default=0)
    bp.add_argument("--json", action="store_true")
    bp.set_defaults(func=cmd_bench_planner)
    bt = bench_sub.add_parser("train", help="time one PPO epoch of the oval TPRL setup (collection vs update)")
    bt.add_argument("--scenario", default=TRAIN_SCENARIO)
    bt.add_argument("--variant", default="tprl", choices=VARIANTS)
    bt.add_argument("--steps-per-epoch", type=int, default=20000, dest="steps_per_epoch")
    bt.add_argument("--epochs", type=int, default=2, help="epochs timed (numbers are per epoch, mean)")
    bt.add_argument("--workers", type=int, default=1)
    bt.add_argument("--seed", type=int, default=0)
    bt.add_argument("--collector", default="direct", choices=("direct", "torchrl"),
                    help="run.collector: direct (default) or TorchRL's Collector, for a side-by-side figure")
    bt.add_argument("--json", action="store_true", help="print one JSON object")
    bt.set_defaults(func=cmd_bench_train)
    bx = bench_sub.add_parser("export", help="per-call time of a policy exported to ONNX / TorchScript vs torch")
    bx.add_argument("--policy", default=None, metavar="RUN_DIR_OR_CHECKPOINT",
                    help="the policy to export (default: a seeded random net of the default PPO architecture)")
    bx.add_argument("--batch", type=int, default=1000, help="observations in the batched calls")
    bx.add_argument("--calls", type=int, default=2000, help="calls per timed round (batched: / 20)")
    bx.add_argument("--repeats", type=int, default=5, help="timed rounds (the figures are their median)")
    bx.add_argument("--json", action="store_true")
    bx.set_defaults(func=cmd_bench_export)
    bsc = bench_sub.add_parser("scale", help="collection throughput with 1..K rollout workers, local or on Ray",
                               description="One pool of K workers, warmed up; then R rounds, each timing every "
                                           "k = 1..K back to back (its first k workers). Efficiency per round = "
                                           "throughput(k) / (k x throughput(1)) of that round; the figures are "
                                           "the medians over the rounds.")
    bsc.add_argument("--max-collectors", type=int_at_least(1), default=None, dest="max_collectors",
                     help="largest K (default: the number of cores)")
    bsc.add_argument("--ray", metavar="ADDRESS", default=None, help="Ray actors at auto | local | HOST:PORT")
    bsc.add_argument("--steps", type=int_at_least(1), default=None,
                     help="simulation steps per worker per batch (default: a worker's share of a default "
                          "training epoch at K collectors, 20000 / K)")
    bsc.add_argument("--batches", type=int_at_least(1), default=1, help="timed batches per k per round")
    bsc.add_argument("--rounds", type=int_at_least(1), default=5,
                     help="rounds, each timing every k once (the figures are their medians)")
    bsc.add_argument("--json", action="store_true")
    bsc.set_defaults(func=cmd_bench_scale)
    bv = bench_sub.add_parser("serve", help="decision server round trip per control step, 1 and 8 clients on "
                                            "loopback (tprl serve)")
    bv.add_argument("--scenario", default=TRAIN_SCENARIO)
    bv.add_argument("--policy", default="rule", help="what the server runs: rule, keep or a RUN directory")
    bv.add_argument("--steps", type=int_at_least(1), default=900, help="frames per run, from the ego's departure")
    bv.add_argument("--repeats", type=int_at_least(1), default=10, help="runs per client (a new session each)")
    bv.add_argument("--clients", type=int_at_least(1), nargs="+", default=[1, 8], help="client counts to time")
    bv.add_argument("--speedup", default="1", type=_speedup,
                    help="frames per client at this multiple of real time (default 1: a frame every step length "
                         "of wall time), or free: as fast as replies come (saturates the server)")
    bv.add_argument("--seed", type=seed, default=0, help="spreads the clients' start times")
    bv.add_argument("--processes", type=int_at_least(0), default=0, help="the server's --processes (default 0)")
    bv.add_argument("--json", action="store_true")
    bv.set_defaults(func=cmd_bench_serve)
    br = bench_sub.add_parser("rules", help="labels + LTL monitors per simulation step")
    br.add_argument("--scenario", default=TRAIN_SCENARIO)
    br.add_argument("--steps", type=int, default=5000)
    br.add_argument("--repeats", type=int, default=5)
    br.add_argument("--json", action="store_true")
    br.set_defaults(func=cmd_bench_rules)
