"""`tprl bench train`: how long one PPO epoch of the oval TPRL setup takes, and where the time goes.

Runs the real trainer (`train` with the paper's PPO defaults, progress bar off) for a few epochs into a
temporary run dir and reads its per-epoch timings: env steps (the whole TPRL env: SUMO, ego driver with hybrid
A* and MPC, rule monitors, observation), the acting policy's forward, the rest of collection (TorchRL collector
and tensordict work) and the update (GAE + 80 gradient steps). A short direct run of the env then splits an env
step into the world step (SUMO + drivers), the rule book (labels + LTL monitors) and the rest.
Targets (issue 12), one 20000-sim-step epoch on one core: tprl <= 4 s, no-skip <= 12 s (TARGET_EPOCH_S; the
other variants share no-skip's per-step path and target).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.scenario import TRAIN_SCENARIO

__all__ = ["TARGET_EPOCH_S", "bench_train", "format_bench"]

#: [s] per 20000-sim-step epoch, by variant
TARGET_EPOCH_S = {"tprl": 4.0, "tprl-mean": 4.0, "no-skip": 12.0, "period-skip": 12.0}


def bench_train(scenario: str = TRAIN_SCENARIO, variant: str = "tprl", steps_per_epoch: int = 20000,
                epochs: int = 2, workers: int = 1, seed: int = 0, env_split_steps: int = 20,
                collector: str = "direct") -> dict[str, Any]:
    """Time `epochs` PPO epochs (numbers are means per epoch) plus an env-internal split over
    `env_split_steps` env steps. Returns `collect_sim_steps_per_s`, `update_s_per_epoch`, `epoch_s` and a
    `breakdown` (seconds per epoch) — see the module docstring."""
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.metrics_log import MetricsLog
    from tprl_sumo.agents.training import train
    from tprl_sumo.layout import RunDir

    path = scenario_mod.resolve_path(scenario).resolve()
    cfg = TrainConfig().with_overrides({
        "env.scenario": str(path), "env.variant": variant, "env.workers": workers, "run.seed": seed,
        "run.epochs": epochs, "run.steps_per_epoch": steps_per_epoch, "run.progress": False,
        "run.tensorboard": False, "run.collector": collector,
    })
    with tempfile.TemporaryDirectory(prefix="tprl-bench-") as tmp:
        out = Path(tmp) / "run"
        t0, c0 = time.perf_counter(), time.process_time()
        train(cfg, out)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows = MetricsLog(RunDir(out), [], False).read()

    def mean(key: str) -> float:
        return statistics.fmean(float(r[key]) for r in rows)

    prev_sim = prev_env = 0
    sim_steps, env_steps = [], []
    for r in rows:
        sim_steps.append(int(r["sim_steps"]) - prev_sim)
        env_steps.append(int(r["env_steps"]) - prev_env)
        prev_sim, prev_env = int(r["sim_steps"]), int(r["env_steps"])
    collect = mean("time_collect_s")
    env_s, policy_s, update_s = mean("time_env_s"), mean("time_policy_s"), mean("time_update_s")
    epoch_s = mean("time_epoch_s")
    target = TARGET_EPOCH_S[variant] * steps_per_epoch / 20000
    res: dict[str, Any] = {
        "scenario": path.stem, "variant": variant, "algo": "ppo", "workers": workers, "epochs": epochs,
        "collector": collector,
        "steps_per_epoch": steps_per_epoch,
        "sim_steps_per_epoch": statistics.fmean(sim_steps),
        "env_steps_per_epoch": statistics.fmean(env_steps),
        "collect_sim_steps_per_s": sum(sim_steps) / sum(float(r["time_collect_s"]) for r in rows),
        "update_s_per_epoch": update_s,
        "epoch_s": epoch_s,
        "target_epoch_s": target,
        "meets_target": epoch_s <= target,
        "setup_s": total - sum(float(r["time_epoch_s"]) for r in rows),
        # CPU time of this process per epoch, setup included: on a shared machine much steadier than wall time
        "cpu_s_per_epoch": cpu / len(rows),
        "breakdown": {
            "env_s": env_s,
            "policy_s": policy_s,
            "collector_overhead_s": max(collect - env_s - policy_s, 0.0),
            "update_s": update_s,
            "other_s": max(epoch_s - collect - update_s, 0.0),
            "env_ms_per_env_step": env_s / statistics.fmean(env_steps) * 1e3,
            "policy_ms_per_env_step": policy_s / statistics.fmean(env_steps) * 1e3,
            "update_ms_per_grad_step": update_s / cfg.ppo.train_iters * 1e3,
        },
        "per_epoch": [{k: float(r[k]) for k in ("time_epoch_s", "time_collect_s", "time_env_s", "time_update_s")}
                      for r in rows],
    }
    if env_split_steps > 0:
        res["env_split"] = _env_split(path, variant, env_split_steps, seed)
    return res


def _env_split(path: Path, variant: str, steps: int, seed: int) -> dict[str, Any]:
    """Per env step [ms]: world step (SUMO + ego drivers), rule book, rest of the env (observation, infos,
    TorchRL env wrapper); uniform random actions."""
    import torch

    from tprl_sumo.envs.torchrl_env import TPRLSingleAgentEnv

    env = TPRLSingleAgentEnv(path, variant=variant)
    try:
        env.set_seed(seed)
        td = env.reset()
        pz = env.pz
        world, book = pz.world, pz.rule_book
        timers = {"world": 0.0, "rules": 0.0}

        def timed(name, fn):
            def wrapper(*a, **k):
                t0 = time.perf_counter()
                try:
                    return fn(*a, **k)
                finally:
                    timers[name] += time.perf_counter() - t0
            return wrapper

        world.step = timed("world", world.step)  # type: ignore[method-assign]
        book.step = timed("rules", book.step)  # type: ignore[method-assign]
        gen = torch.Generator().manual_seed(seed)
        n_sim, t0 = 0, time.perf_counter()
        for _ in range(steps):
            td["action"] = torch.randint(0, 3, (), generator=gen)
            td = env.step(td)
            n_sim += int(td["next", "sim_steps"].item())
            done = bool(td["next", "done"].item())
            td = env.reset() if done else td["next"]
            if done:  # the reset built a new rule book
                book = pz.rule_book
                book.step = timed("rules", book.step)  # type: ignore[method-assign]
        wall = time.perf_counter() - t0
    finally:
        env.close()
    return {
        "env_steps": steps, "sim_steps": n_sim,
        "env_ms_per_env_step": wall / steps * 1e3,
        "world_ms": timers["world"] / steps * 1e3,
        "rules_ms": timers["rules"] / steps * 1e3,
        "rest_ms": (wall - timers["world"] - timers["rules"]) / steps * 1e3,
        "sim_steps_per_s": n_sim / wall,
    }


def format_bench(res: dict[str, Any]) -> str:
    b = res["breakdown"]
    lines = [
        f"PPO {res['variant']} on {res['scenario']} ({res['workers']} worker(s)), {res['epochs']} epochs of "
        f"{res['steps_per_epoch']} sim steps ({res['env_steps_per_epoch']:.0f} env steps):",
        f"  epoch {res['epoch_s']:.2f} s (target <= {res['target_epoch_s']:.0f} s: "
        f"{'met' if res['meets_target'] else 'NOT met'}); collect {res['collect_sim_steps_per_s']:.0f} sim steps/s;"
        f" update {res['update_s_per_epoch']:.3f} s/epoch; setup {res['setup_s']:.1f} s",
        f"  per epoch: env {b['env_s']:.2f} s ({b['env_ms_per_env_step']:.1f} ms/env step), policy "
        f"{b['policy_s']:.3f} s, collector overhead {b['collector_overhead_s']:.3f} s, update {b['update_s']:.3f} s "
        f"({b['update_ms_per_grad_step']:.2f} ms/grad step), other {b['other_s']:.3f} s",
    ]
    if "env_split" in res:
        s = res["env_split"]
        lines.append(f"  inside an env step ({s['env_steps']} random steps): world (SUMO + driver) "
                     f"{s['world_ms']:.1f} ms, rules {s['rules_ms']:.1f} ms, rest {s['rest_ms']:.1f} ms "
                     f"({s['sim_steps_per_s']:.0f} sim steps/s)")
    return "\n".join(lines)
