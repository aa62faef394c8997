"""`tprl bench scale`: collection throughput with 1, 2, ... K rollout workers, locally and on Ray.

Weak scaling, as training uses the workers: each of k workers collects the same number of env steps per
batch (no-skip on the oval by default, an action every simulation step), so an ideal pool of k workers
collects k times the steps of one in the same time. efficiency(k) = throughput(k) / (k x throughput(1)).
Each k gets a fresh pool; one warm-up batch (process start, SUMO start, imports) is not timed, then
`batches` timed ones. Target (issue 14): efficiency >= 0.85 at k = the number of cores, on an idle machine.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

__all__ = ["bench_scale"]


def bench_scale(max_collectors: int | None = None, ray_address: str | None = None, scenario: str = "oval_train",
                variant: str = "no-skip", steps_per_worker: int = 2000, batches: int = 2,
                seed: int = 0) -> dict[str, Any]:
    """Throughput [sim steps/s] of k = 1..max_collectors rollout workers (default: the cores), and their
    efficiency against k x the one-worker throughput, local processes or (with `ray_address`) Ray actors."""
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.env_handle import build_env
    from tprl_sumo.agents.ppo import acting_policy
    from tprl_sumo.agents.rollout_workers import RolloutWorkers
    from tprl_sumo.agents.seeding import epoch_seed

    kmax = max_collectors or os.cpu_count() or 1
    rows = []
    for k in range(1, kmax + 1):
        cfg = TrainConfig().with_overrides({"env.scenario": scenario, "env.variant": variant, "run.seed": seed,
                                            "run.collectors": k, "run.ray": ray_address or "",
                                            "run.progress": False})
        envh = build_env(cfg)
        policy = acting_policy(envh, cfg)
        frames = k * (steps_per_worker // envh.sim_per_env_step or 1)
        pool = RolloutWorkers(cfg, envh, policy, frames, acting_policy, ray_address)
        try:
            it = iter(pool)
            pool.set_seed(epoch_seed(seed, 0))
            pool.reset()
            next(it)  # warm-up
            walls, sims = [], []
            for b in range(batches):
                pool.set_seed(epoch_seed(seed, b + 1))
                pool.reset()
                t0 = time.perf_counter()
                data = next(it)
                walls.append(time.perf_counter() - t0)
                sims.append(float(data["next", "sim_steps"].sum()) if envh.group is None else
                            float(data["next", envh.group, "info", "sim_steps"].amax(-2).sum()))
            thr = sum(sims) / sum(walls)
            rows.append({"collectors": k, "sim_steps_per_s": thr, "batch_s_median": statistics.median(walls),
                         "nodes": pool.node_summary})
        finally:
            pool.shutdown()
            envh.close()
    one = rows[0]["sim_steps_per_s"]
    for r in rows:
        r["efficiency"] = r["sim_steps_per_s"] / (r["collectors"] * one)
    return {"scenario": scenario, "variant": variant, "steps_per_worker": steps_per_worker, "batches": batches,
            "ray": ray_address, "cores": os.cpu_count(), "rows": rows,
            "efficiency_at_max": rows[-1]["efficiency"], "target_efficiency": 0.85,
            "meets_target": rows[-1]["efficiency"] >= 0.85}
