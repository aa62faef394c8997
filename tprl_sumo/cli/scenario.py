"""`tprl scenario check|run|new|list|show` and `tprl nets build`: author and try scenarios and maps."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from tprl_sumo.cli.argtypes import int_at_least, positive_float, seed
from tprl_sumo.cli.output import print_json
from tprl_sumo.errors import UserError

__all__ = ["register"]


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


def cmd_scenario_new(args: argparse.Namespace) -> int:
    from tprl_sumo.authoring.new import new_scenario

    path = new_scenario(args.net, args.out, egos=args.egos, targets=args.targets, force=args.force)
    print(f"{path}: written; `tprl scenario check {path}` accepts it, `tprl scenario show {path} --png P.png` "
          f"draws it")
    return 0


def cmd_scenario_list(args: argparse.Namespace) -> int:
    from tprl_sumo.authoring.catalogue import catalogue

    cat = catalogue()
    if args.json:
        print_json(cat)
        return 0
    print("built-in scenarios (a name works wherever a scenario file does):")
    for s in cat["scenarios"]:
        extra = ", [randomize]" if s["randomize"] else ""
        print(f"  {s['name']:<22} net {s['net']:<10} {s['targets']} target(s), {s['egos']} ego(s), "
              f"{s['ego_laps']} laps{extra}: {s['description']}")
    print("built-in nets (`tprl scenario new --net NAME`):")
    for n in cat["nets"]:
        print(f"  {n['name']:<10} {n['edges']} edges, lanes {n['lanes_per_edge']} x {n['lane_width_m']} m, "
              f"limit {n['speed_limit_mps']} m/s, routes {', '.join(n['routes']) or '-'}")
    return 0


def cmd_scenario_show(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.authoring.show import draw_scenario

    if args.png.suffix.lower() != ".png":
        raise UserError(f"--png {args.png}: must end in .png")
    sc = scenario.load(args.file)
    print(draw_scenario(sc, args.png))
    return 0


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
    from tprl_sumo.sim.scenario_run import run_scenario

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
        print_json(summary)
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


def register(sub: argparse._SubParsersAction) -> None:
    """Add `nets` and `scenario` to the `tprl` subparsers."""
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

    sc_p = sub.add_parser("scenario", help="check, run, write, list and draw scenario files")
    sc_sub = sc_p.add_subparsers(dest="scenario_command", metavar="ACTION")
    sc_sub.required = True
    c = sc_sub.add_parser("check", help="validate scenario files (all problems in one pass)")
    c.add_argument("files", nargs="+", help="scenario files, or built-in scenario names (oval_train, ...)")
    c.set_defaults(func=cmd_scenario_check)
    r = sc_sub.add_parser("run", help="run a scenario headless and print a summary")
    r.add_argument("file", help="a scenario file or a built-in scenario name")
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
    n = sc_sub.add_parser("new", help="write a commented scenario for a net (routes found in it, sizes from its lanes)")
    n.add_argument("--net", required=True, help="a built-in net (oval, crossroad) or a .net.xml file")
    n.add_argument("--out", type=Path, required=True, help="the scenario file to write (FILE.toml)")
    n.add_argument("--egos", type=int_at_least(1), default=1, help="number of egos (default 1)")
    n.add_argument("--targets", type=int_at_least(0), default=1, help="number of SUMO-driven targets (default 1)")
    n.add_argument("--force", action="store_true", help="overwrite an existing file")
    n.set_defaults(func=cmd_scenario_new)
    ls = sc_sub.add_parser("list", help="the built-in scenarios and nets")
    ls.add_argument("--json", action="store_true", help="print one JSON object")
    ls.set_defaults(func=cmd_scenario_list)
    sh = sc_sub.add_parser("show", help="draw a scenario: lanes, routes, departures, a scale bar (PNG)")
    sh.add_argument("file", help="a scenario file or a built-in scenario name")
    sh.add_argument("--png", type=Path, required=True, help="output image (OUT.png)")
    sh.set_defaults(func=cmd_scenario_show)
