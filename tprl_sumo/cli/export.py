"""`tprl export`: a trained policy as an ONNX or TorchScript file that takes the raw SI observation."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tprl_sumo.cli.output import print_json

__all__ = ["register"]

#: (the library's tuples, spelled here so `tprl --help` does not import torch)
_FORMATS = ("onnx", "torchscript")
_ONNX_OPSET = 20


def cmd_export(args: argparse.Namespace) -> int:
    from tprl_sumo.bridge.export import export_policy

    res = export_policy(args.source, args.format, args.out, ego=args.ego, scenario=args.scenario,
                        opset=args.opset, force=args.force)
    meta = res.meta
    if args.json:
        print_json({"model": str(res.model), "sidecar": str(res.sidecar), **meta})
        return 0
    sc = meta["scaling"]
    print(f"exported {meta['policy']['algo']} policy {meta['policy']['file']} (epoch {meta['policy']['epoch']}, "
          f"trained on {meta['trained']['scenario']}) as {meta['model_format']}: {res.model}")
    print(f"input {meta['input']['name']} [batch, {len(sc['divisors'])}] = "
          f"{', '.join(f'{n} [{u}]' for n, u in zip(meta['input']['names'], meta['input']['units']))}; folded "
          f"divisors {sc['divisors']} (ego {sc['ego']})")
    print(f"outputs {', '.join(o['name'] for o in meta['outputs'])}; actions "
          f"{', '.join(f'{k} {v}' for k, v in meta['actions'].items())}; described in {res.sidecar}")
    if sc["randomized_speed_factor"] is not None:
        print(f"tprl: note: the run trained with env.randomize over speed factors {sc['randomized_speed_factor']}: "
              f"v and r_s were divided by each episode's drawn speed; the export folds the scenario file's "
              f"(desired speed {sc['desired_speed_m_s']} m/s)", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `export` to the `tprl` subparsers."""
    ex = sub.add_parser("export", help="a trained policy as ONNX or TorchScript (raw SI observation in)",
                        description="Export the policy of a training run or checkpoint with the observation "
                                    "scaling of its training scenario folded in; FILE.json beside FILE describes "
                                    "the input, the outputs and where it was trained (docs/bridge.md).")
    ex.add_argument("source", metavar="RUN_DIR_OR_CHECKPOINT",
                    help="a `tprl train` run directory (its policy.pt, else checkpoints/latest.pt), a policy.pt or "
                         "a checkpoint file")
    ex.add_argument("--format", choices=_FORMATS, required=True, help="onnx (opset --opset) or torchscript")
    ex.add_argument("--out", type=Path, required=True, metavar="FILE",
                    help="the model file to write (e.g. policy.onnx); its sidecar is FILE.json")
    ex.add_argument("--ego", default=None,
                    help="whose observation scaling, when the training scenario's egos differ in size, speed or "
                         "lanes")
    ex.add_argument("--scenario", default=None,
                    help="the training scenario file, when the one the run recorded has moved (its name must match)")
    ex.add_argument("--opset", type=int, default=_ONNX_OPSET, help=f"ONNX opset, 18..{_ONNX_OPSET}")
    ex.add_argument("--force", action="store_true", help="replace FILE and FILE.json if they exist")
    ex.add_argument("--json", action="store_true", help="print the sidecar (and the two paths) as one JSON object")
    ex.set_defaults(func=cmd_export)
