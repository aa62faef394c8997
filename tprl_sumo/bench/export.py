"""`tprl bench export`: what one decision of an exported policy costs, beside the torch policy it came from.

The policy is a run's (`source`) or, without one, a seeded random net of the default PPO architecture on the
oval (the speed depends on the layer sizes only). Timed per call, the median of `repeats` rounds of `calls`
calls each: `LoadedPolicy.act` on one scaled observation (what `tprl evaluate` runs per decision), the eager
export module, the TorchScript file through `torch.jit.load`, and the ONNX file through onnxruntime (when it is
installed), each on one observation and on a batch; also how long each export took [s].
"""

from __future__ import annotations

import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["bench_export"]


def _random_run(root: Path, seed: int) -> Path:
    """A run directory holding only a policy.pt: the default PPO net (seeded weights) on the oval."""
    import torch

    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.policy import build_mlp, policy_record

    cfg = TrainConfig()
    torch.manual_seed(seed)
    net = build_mlp(5, 3, cfg.ppo.hidden, cfg.ppo.activation)
    rec = policy_record(net, algo="ppo", variant=cfg.env.variant, scenario="oval_train", obs_size=5,
                        rule_names=["R1", "R2"], hidden=list(cfg.ppo.hidden), activation=cfg.ppo.activation, epoch=0,
                        config=cfg.to_dict())
    root.mkdir(parents=True, exist_ok=True)
    torch.save(rec, root / "policy.pt")
    return root


def _per_call_us(fn: Callable[[], Any], calls: int, repeats: int) -> float:
    """Median over `repeats` rounds of the mean time of one of `calls` calls [µs]."""
    fn()  # warm-up (lazy initialisation, allocator)
    rounds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        rounds.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(rounds)


def bench_export(source: str | Path | None = None, *, batch: int = 1000, calls: int = 2000, repeats: int = 5,
                 seed: int = 0) -> dict[str, Any]:
    """Per-call times [µs] of the torch policy and its ONNX / TorchScript exports, and the export times [s]."""
    import importlib.util

    import torch

    from tprl_sumo.agents.policy import load_policy
    from tprl_sumo.bridge.export import export_policy

    torch.set_num_threads(1)  # one core per process, as training and evaluation run
    # export_s: the first export of each format in the process, the exporter's imports included
    with tempfile.TemporaryDirectory(prefix="tprl-bench-export-") as tmp:
        root = Path(tmp)
        src = Path(source) if source is not None else _random_run(root / "run", seed)
        policy = load_policy(src)
        exports: dict[str, Any] = {}
        export_s: dict[str, float] = {}
        for fmt, name in (("torchscript", "policy.pt"), ("onnx", "policy.onnx")):
            if fmt == "onnx" and importlib.util.find_spec("onnxscript") is None:
                continue
            t0 = time.perf_counter()
            exports[fmt] = export_policy(src, fmt, root / name)
            export_s[fmt] = round(time.perf_counter() - t0, 2)
        divisors = np.asarray(exports["torchscript"].meta["scaling"]["divisors"], dtype=np.float32)
        rng = np.random.default_rng(seed)
        obs_si = (rng.uniform(-1.0, 1.0, size=(batch, len(divisors))) * divisors).astype(np.float32)
        obs_scaled = (obs_si / divisors).astype(np.float32)
        one_si, one_scaled = obs_si[:1], obs_scaled[0]
        res: dict[str, Any] = {"policy": str(source) if source is not None else
                               f"a random net of the default PPO architecture (seed {seed})", "algo": policy.algo,
                               "hidden": list(policy.meta.get("hidden", [])), "batch": batch, "calls": calls,
                               "repeats": repeats, "torch_threads": torch.get_num_threads(), "export_s": export_s}
        big = max(1, calls // 20)  # fewer calls for the batch
        res["torch_act_us"] = round(_per_call_us(lambda: policy.act(one_scaled), calls, repeats), 1)
        res["torch_batch_us"] = round(_per_call_us(lambda: policy.act_batch(obs_scaled), big, repeats), 1)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # (torch.jit.load's deprecation note)
            ts = torch.jit.load(str(exports["torchscript"].model))
            t_one, t_big = torch.from_numpy(one_si), torch.from_numpy(obs_si)
            res["torchscript_one_us"] = round(_per_call_us(lambda: ts(t_one), calls, repeats), 1)
            res["torchscript_batch_us"] = round(_per_call_us(lambda: ts(t_big), big, repeats), 1)
        if "onnx" in exports and importlib.util.find_spec("onnxruntime") is not None:
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = opts.inter_op_num_threads = 1
            sess = ort.InferenceSession(str(exports["onnx"].model), opts, providers=["CPUExecutionProvider"])
            res["onnxruntime_one_us"] = round(_per_call_us(lambda: sess.run(None, {"obs": one_si}), calls, repeats), 1)
            res["onnxruntime_batch_us"] = round(_per_call_us(lambda: sess.run(None, {"obs": obs_si}), big, repeats), 1)
            res["onnxruntime"] = ort.__version__
        else:
            res["onnxruntime"] = None  # not installed: pip install onnxruntime
    return res

