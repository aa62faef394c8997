"""`tprl rules list|explain`: the rule catalogue a scenario can pull rules from (`[[rules]] use = ID`)."""

from __future__ import annotations

import argparse

from tprl_sumo.cli.output import print_json
from tprl_sumo.errors import UserError

__all__ = ["register"]


def cmd_rules_list(args: argparse.Namespace) -> int:
    from tprl_sumo.catalogue import catalogue

    rules = catalogue()
    if args.json:
        print_json({rid: {"formula": str(r.formula()), "summary": r.summary} for rid, r in rules.items()})
        return 0
    width = max(len(rid) for rid in rules)
    for rid, r in rules.items():
        print(f"{rid:<{width}}  {r.formula()}")
        print(f"{'':<{width}}  {r.summary}")
    return 0


def cmd_rules_explain(args: argparse.Namespace) -> int:
    from tprl_sumo.catalogue import CatalogueError, catalogue_rule
    from tprl_sumo.ltl import bounded_invariant_body, future_horizon, has_past_operators

    try:
        r = catalogue_rule(args.id)
    except CatalogueError as exc:
        raise UserError(f"rules explain: {exc.message}") from None
    formula = r.formula()
    body = bounded_invariant_body(formula)
    delay = future_horizon(body, args.step_length) if body is not None else 0
    res = {
        "id": r.id,
        "formula": str(formula),
        "template": r.template,
        "summary": r.summary,
        "labels": list(r.labels),
        "parameters": {k: {"value": v, "doc": r.parameter_docs.get(k, "")} for k, v in r.parameters.items()},
        "source": r.source,
        "robustness_unit": r.unit,
        "robustness_scale": r.scale,
        "past_time": has_past_operators(formula),
        "delay_steps": delay,
        "step_length_s": args.step_length,
    }
    if args.json:
        print_json(res)
        return 0
    print(f"{r.id}: {r.summary}")
    print(f"  formula     {formula}")
    if r.parameters:
        print(f"  template    {r.template}")
        for k, v in r.parameters.items():
            print(f"  parameter   {k} = {v:g}  {r.parameter_docs.get(k, '')}")
    print(f"  labels      {', '.join(r.labels)}  (docs/rules.md, Labels)")
    print(f"  robustness  [{r.unit}], scale {r.scale:g} in the robustness reward preset")
    print(f"  verdicts    {'delayed by ' + str(delay) + ' steps' if delay else 'at the step itself'} "
          f"(at {args.step_length:g} s per step)")
    print(f"  source      {r.source}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `rules` to the `tprl` subparsers."""
    rules = sub.add_parser("rules", help="the rule catalogue (ids a scenario's [[rules]] can `use`)")
    rules_sub = rules.add_subparsers(dest="rules_command", metavar="WHAT")
    rules_sub.required = True
    rl = rules_sub.add_parser("list", help="every catalogue rule: id, formula, summary")
    rl.add_argument("--json", action="store_true")
    rl.set_defaults(func=cmd_rules_list)
    re_ = rules_sub.add_parser("explain", help="one rule: formula, labels, parameters, source, delay")
    re_.add_argument("id", help="catalogue id (see `tprl rules list`)")
    re_.add_argument("--step-length", type=float, default=0.02, help="simulation step for the delay [s]")
    re_.add_argument("--json", action="store_true")
    re_.set_defaults(func=cmd_rules_explain)
