"""`tprl` command line: parse arguments, call the library, print results. Bad input exits with status 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from tprl_sumo.argtypes import int_at_least, positive_float, seed
from tprl_sumo.errors import UserError, exit_status

__all__ = ["main", "build_parser"]


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=None, sort_keys=False))


# ------------------------------------------------------------------------------------------------ commands
def cmd_nets_build(args: argparse.Namespace) -> int:
    from tprl_sumo import nets

    if args.check:
        differ = nets.diff_against_committed(args.names or None)
        if differ:
            print(f"nets differ from a fresh build: {', '.join(differ)} (run `tprl nets build`)")
            return 1
        print("all nets equal a fresh build")
        return 0
    if args.scale != 1.0 and args.out is None:
        raise UserError("--scale other than 1 needs --out DIR (the committed model-scale nets are never overwritten)")
    built = nets.build(args.names or None, scale=args.scale, out_dir=args.out)
    for p in built:
        print(p)
    return 0


def cmd_scenario_check(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.errors import ScenarioError

    bad = 0
    for f in args.files:
        try:
            sc = scenario.load(f)
        except ScenarioError as exc:
            bad += 1
            for line in exc.lines():
                print(line, file=sys.stderr)
            continue
        print(f"{f}: ok ({sc.name}: net {sc.net}, {len(sc.vehicles)} vehicles, {len(sc.rules)} rules)")
    return 2 if bad else 0


def _driver_factory(name: str, policy: str | None) -> Callable | None:
    if policy is not None:
        from tprl_sumo.planning.driver import PlannerDriver
        from tprl_sumo.planning.policies import make_policy

        return lambda vid: PlannerDriver(policy=make_policy(policy))
    if name == "sumo":
        return None
    if name == "planner":
        from tprl_sumo.planning.driver import PlannerDriver

        return lambda vid: PlannerDriver()
    if name == "override":
        from tprl_sumo.sim.drivers import LaneKeepOverride

        return lambda vid: LaneKeepOverride()
    raise UserError(f"--ego-driver: unknown driver {name!r}")


def cmd_scenario_run(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.sim.recording import prepare_record_dir
    from tprl_sumo.sim.run import run_scenario

    sc = scenario.load(args.file)
    record = prepare_record_dir(args.record) if args.record else None
    if args.policy is not None and args.ego_driver not in ("planner", None):
        raise UserError(f"--policy {args.policy} drives the egos with the planner; it cannot be combined with "
                        f"--ego-driver {args.ego_driver}")
    driver = "planner" if args.policy else (args.ego_driver or "sumo")
    summary = run_scenario(
        sc,
        _driver_factory(driver, args.policy),
        duration=args.duration,
        seed=args.seed,
        record_dir=record,
        progress=not args.json and not args.no_progress,
        driver_name=driver if not args.policy else f"planner+{args.policy}",
    )
    if args.json:
        _print_json(summary)
    else:
        print(_format_summary(summary))
        if record:
            print(f"recording: {record}")
    return 0


def _format_summary(s: dict) -> str:
    lines = [
        f"scenario {s['scenario']} (seed {s['seed']}, ego driver {s['ego_driver']}): "
        f"{s['sim_time_s']:.2f} sim s in {s['sim_steps']} steps, {s['wall_time_s']:.2f} s wall",
    ]
    for vid, v in s["vehicles"].items():
        lines.append(f"  {vid:<12} {v['role']:<6} laps {v['laps']:>3}  distance {v['distance_m']:8.2f} m  "
                     f"mean speed {v['mean_speed_mps']:.3f} m/s")
        if "driver" in v:
            d = v["driver"]
            lines.append(f"  {'':<12} commands accepted {d['commands_accepted']} refused {d['commands_refused']} "
                         f"{d['refusals'] or ''}  lane changes {d['lane_changes_completed']}  "
                         f"emergency brakes {d['emergency_brakes']}")
    lines.append(f"  collisions {s['collisions']}  teleports {s['teleports']}  "
                 f"episode complete {'yes' if s['episode_complete'] else 'no'}")
    return "\n".join(lines)


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.sim.run import bench_sim

    res = bench_sim(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats)
    if args.json:
        _print_json(res)
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0


def _emit(res: dict, as_json: bool) -> None:
    if as_json:
        _print_json(res)
    else:
        for k, v in res.items():
            print(f"{k}: {v}")


def cmd_bench_env(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.planning.bench import bench_env

    _emit(bench_env(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats), args.json)
    return 0


def cmd_bench_mpc(args: argparse.Namespace) -> int:
    from tprl_sumo.planning.mpc import bench_mpc

    res = bench_mpc(seed=args.seed)
    res.pop("scenarios", None) if not args.verbose else None
    _emit(res, args.json)
    return 0


def cmd_bench_planner(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.planning.driver import corridor_for
    from tprl_sumo.planning.hybrid_astar import bench_planner
    from tprl_sumo.sim.route import route_geometry

    corridors = {}
    for path in args.scenarios:
        sc = scenario.load(path)
        ego = sc.egos[0]
        corridors[sc.net] = corridor_for(route_geometry(str(sc.net_file), ego.route, ego.loop))
    _emit(bench_planner(n=args.n, seed=args.seed, corridors=corridors), args.json)
    return 0


def cmd_bench_rules(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.rules import bench_rules

    _emit(bench_rules(scenario.load(args.scenario), steps=args.steps, repeats=args.repeats), args.json)
    return 0


def cmd_plot_plan(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.planning.snapshot import plot_scenario_plan

    res = plot_scenario_plan(scenario.load(args.scenario), args.out, at=args.at, direction=args.direction)
    _emit(res, args.json)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tprl_sumo.evaluation.evaluate import evaluate

    metrics = evaluate(args.policy, args.scenario, args.out, laps=args.laps, seed=args.seed,
                       progress=not args.json, actions=args.actions)
    if args.json:
        _print_json(metrics)
    else:
        comp = ", ".join(f"{k} {v:.3f}" for k, v in metrics["rule_compliance"].items())
        print(f"evaluated {args.policy} on {args.scenario}: compliance {comp}; emergency brakes "
              f"{metrics['emergency_brakes']} ({metrics['emergency_brake_rate']:.2f}/lap); time cost "
              f"{metrics['time_cost_s']:.1f} s; collisions {metrics['collisions']}; laps {metrics['laps_completed']}; "
              f"commands {metrics['commands']}")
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
                    train_scenario=args.train_scenario, epochs=args.epochs)
    print(f"reproduction ({args.budget}): {res['finished']}/{res['jobs']} jobs done in {res['wall_s']:.0f} s; "
          f"report in {Path(args.out) / 'report'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from tprl_sumo.demo import DemoConfig, run_demo

    run_demo(DemoConfig(out=args.out, epochs=args.epochs, seed=args.seed))
    return 0


# --------------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tprl", description="Rule-obeying lane-change agents on SUMO (TPRL).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    d = sub.add_parser("demo", help="the main job: train TPRL PPO briefly, evaluate, report, replay bundle")
    d.add_argument("--out", type=Path, default=Path("tprl-demo"))
    d.add_argument("--epochs", type=int, default=4, help="training epochs of 20000 simulation steps")
    d.add_argument("--seed", type=seed, default=0)
    d.set_defaults(func=cmd_demo)

    ev = sub.add_parser("evaluate", help="test a frozen policy (run dir, checkpoint, rule, keep, sumo)")
    ev.add_argument("policy", help="a training run directory, a checkpoint file, or rule / keep / sumo")
    ev.add_argument("--scenario", default="scenarios/crossroad_test.toml")
    ev.add_argument("--out", type=Path, required=True, help="new directory for metrics, trace and recording")
    ev.add_argument("--laps", type=int, default=10, help="ego laps to drive")
    ev.add_argument("--seed", type=seed, default=None)
    ev.add_argument("--actions", choices=["greedy", "sample"], default="greedy",
                    help="learned policies: greedy = argmax (default); sample = draw commands as in training "
                         "(PPO from its distribution, DDQN epsilon-greedy at eps_end), seeded by --seed")
    ev.add_argument("--json", action="store_true", help="print metrics.json")
    ev.set_defaults(func=cmd_evaluate)

    from tprl_sumo.agents.cli import register as register_train
    from tprl_sumo.replay.cli import register as register_replay

    register_train(sub)
    register_replay(sub)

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
    rr.add_argument("--algos", nargs="+", choices=["ppo", "ddqn"], default=["ppo", "ddqn"],
                    help="a part of the comparison: these algorithms only")
    rr.add_argument("--variants", nargs="+", choices=["no-skip", "period-skip", "tprl", "tprl-mean"],
                    default=["no-skip", "period-skip", "tprl", "tprl-mean"], help="these variants only")
    rr.add_argument("--train-scenario", default=None,
                    help="train on this scenario instead of scenarios/oval_train.toml "
                         "(e.g. scenarios/oval_train_progress.toml)")
    rr.add_argument("--epochs", type=int_at_least(1), default=None, help="override the budget's epochs")
    rr.set_defaults(func=cmd_reproduce)

    nets_p = sub.add_parser("nets", help="SUMO maps")
    nets_sub = nets_p.add_subparsers(dest="nets_command", metavar="ACTION")
    nets_sub.required = True
    b = nets_sub.add_parser("build", help="regenerate the *.net.xml from the plain-XML sources with netconvert")
    b.add_argument("names", nargs="*", help="built-in nets to build (default: all)")
    b.add_argument("--scale", type=positive_float, default=1.0,
                   help="geometry and speed factor (e.g. 7 = full-size cars); needs --out")
    b.add_argument("--out", type=Path, default=None, help="output directory for a scaled build")
    b.add_argument("--check", action="store_true", help="only check that a fresh build equals the committed nets")
    b.set_defaults(func=cmd_nets_build)

    sc_p = sub.add_parser("scenario", help="check and run scenario files")
    sc_sub = sc_p.add_subparsers(dest="scenario_command", metavar="ACTION")
    sc_sub.required = True
    c = sc_sub.add_parser("check", help="validate scenario files (all problems in one pass)")
    c.add_argument("files", nargs="+")
    c.set_defaults(func=cmd_scenario_check)
    r = sc_sub.add_parser("run", help="run a scenario headless and print a summary")
    r.add_argument("file")
    r.add_argument("--ego-driver", choices=["sumo", "override", "planner"], default=None,
                   help="sumo (default): SUMO drives the egos; override: a scripted lane-keeping override; "
                        "planner: hybrid A* + MPC + emergency brake, never changing lanes unless a policy asks")
    r.add_argument("--policy", choices=["rule", "keep"], default=None,
                   help="high-level policy of the planner: rule = the hand-crafted reference, keep = never change")
    r.add_argument("--duration", type=positive_float, default=None, help="simulated seconds to run [s]")
    r.add_argument("--seed", type=seed, default=None)
    r.add_argument("--record", type=Path, default=None, help="write a recording (steps.csv, fcd.xml) to DIR")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=cmd_scenario_run)

    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    bench_sub.required = True
    bs = bench_sub.add_parser("sim", help="bare SUMO steps/s on the oval scenario (the ceiling)")
    bs.add_argument("--scenario", default="scenarios/oval_train.toml")
    bs.add_argument("--steps", type=int, default=20000)
    bs.add_argument("--repeats", type=int, default=5)
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(func=cmd_bench_sim)
    be = bench_sub.add_parser("env", help="full stack (rule policy + planner + MPC + brake + SUMO) vs bare SUMO")
    be.add_argument("--scenario", default="scenarios/oval_train.toml")
    be.add_argument("--steps", type=int, default=20000)
    be.add_argument("--repeats", type=int, default=3)
    be.add_argument("--json", action="store_true")
    be.set_defaults(func=cmd_bench_env)
    bm = bench_sub.add_parser("mpc", help="MPC solve time and tracking error (lane change, curve, junction turn)")
    bm.add_argument("--seed", type=seed, default=0)
    bm.add_argument("--verbose", action="store_true", help="include the per-scenario breakdown")
    bm.add_argument("--json", action="store_true")
    bm.set_defaults(func=cmd_bench_mpc)
    bp = bench_sub.add_parser("planner", help="hybrid A* on seeded random lane-change situations on both maps")
    bp.add_argument("--scenarios", nargs="+", default=["scenarios/oval_train.toml", "scenarios/crossroad_test.toml"],
                    help="the ego routes of these scenarios give the maps")
    bp.add_argument("-n", type=int, default=240, help="situations (cycled over the maps)")
    bp.add_argument("--seed", type=seed, default=0)
    bp.add_argument("--json", action="store_true")
    bp.set_defaults(func=cmd_bench_planner)
    from tprl_sumo.agents.cli import register_bench as register_bench_train

    register_bench_train(bench_sub)
    br = bench_sub.add_parser("rules", help="labels + LTL monitors per simulation step")
    br.add_argument("--scenario", default="scenarios/oval_train.toml")
    br.add_argument("--steps", type=int, default=5000)
    br.add_argument("--repeats", type=int, default=5)
    br.add_argument("--json", action="store_true")
    br.set_defaults(func=cmd_bench_rules)

    plot = sub.add_parser("plot", help="figures for debugging and the docs")
    plot_sub = plot.add_subparsers(dest="plot_command", metavar="WHAT")
    plot_sub.required = True
    pp = plot_sub.add_parser("plan", help="a planned lane change: road, predictions, plan and tracked path (PNG)")
    pp.add_argument("--scenario", default="scenarios/oval_train.toml")
    pp.add_argument("--at", type=positive_float, default=20.0, help="simulated time of the command [s]")
    pp.add_argument("--direction", choices=["left", "right"], default="left")
    pp.add_argument("--out", type=Path, default=Path("plan.png"))
    pp.add_argument("--json", action="store_true")
    pp.set_defaults(func=cmd_plot_plan)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return exit_status(args.func, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
