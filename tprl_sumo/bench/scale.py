"""`tprl bench scale`: collection throughput with 1, 2, ... K rollout workers, locally and on Ray.

Weak scaling, as training uses the workers: each of k workers collects the same number of env steps per
batch (no-skip on the oval by default, an action every simulation step), so an ideal pool of k workers
collects k times the steps of one in the same time. efficiency(k) = throughput(k) / (k x throughput(1)).

On a machine shared with other jobs the load drifts, so a throughput of one worker measured a minute before
that of K says little about their ratio. Hence: one pool of K workers is started and warmed up first (one
untimed batch of all K: process start, SUMO start, imports), and k workers are its first k (the others idle
meanwhile; a pool per k would need K(K+1)/2 processes, more CPUs than a K-CPU Ray cluster has). Then `rounds`
rounds each time `batches` batches of every k back to back, k = 1..K in even rounds and K..1 in odd ones (a
steady drift then favours no k). A round's efficiency of k is its throughput(k) / (k x its throughput(1)); a
row reports the median over the rounds of its throughput and of its efficiency, and `efficiency_at_max` is the
median efficiency at K. Each batch starts from fresh resets seeded from (seed, round, batch), the same for every
k, so every k does the same work per worker. Target (issue 14): efficiency >= 0.85 at k = the number of cores,
on an idle machine.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

from tprl_sumo.errors import UserError

__all__ = ["bench_scale"]


def _load() -> float | None:
    """The 1-minute load average (None where the OS has none): how busy the machine was around the run."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


def bench_scale(max_collectors: int | None = None, ray_address: str | None = None, scenario: str = "oval_train",
                variant: str = "no-skip", steps_per_worker: int | None = None, batches: int = 1, rounds: int = 5,
                seed: int = 0) -> dict[str, Any]:
    """Throughput [sim steps/s] of k = 1..max_collectors rollout workers (default: the cores) and their
    efficiency against k x the one-worker throughput of the same round, local processes or (with
    `ray_address`) Ray actors; see the module docstring for the rounds. `steps_per_worker` defaults to what a
    worker collects per epoch in a default training with max_collectors collectors (run.steps_per_epoch / K):
    a batch then costs what an epoch's collection costs, fixed costs per batch (weights out, samples back)
    included in the proportion training sees them."""
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.env_handle import build_env
    from tprl_sumo.agents.ppo import acting_policy
    from tprl_sumo.agents.rollout_workers import RolloutWorkers
    from tprl_sumo.agents.seeding import epoch_seed

    kmax = max_collectors or os.cpu_count() or 1
    if steps_per_worker is None:
        steps_per_worker = max(1, TrainConfig().run.steps_per_epoch // kmax)
    for name, value in (("--max-collectors", kmax), ("--steps", steps_per_worker), ("--batches", batches),
                        ("--rounds", rounds)):
        if value < 1:
            raise UserError(f"{name}: must be >= 1 (got {value})")
    load_start = _load()
    cfg = TrainConfig().with_overrides({"env.scenario": scenario, "env.variant": variant, "run.seed": seed,
                                        "run.collectors": kmax, "run.ray": ray_address or "", "run.progress": False})
    envh = build_env(cfg)
    ks = list(range(1, kmax + 1))
    thr: dict[int, list[float]] = {k: [] for k in ks}  # per k, per round [sim steps/s]
    walls: dict[int, list[float]] = {k: [] for k in ks}  # per k, every timed batch [s]
    nodes: dict[int, str] = {}
    try:
        frames = kmax * (steps_per_worker // envh.sim_per_env_step or 1)  # env steps of a batch of all K
        pool = RolloutWorkers(cfg, envh, acting_policy(envh, cfg), frames, acting_policy, ray_address)
        try:
            pool.set_seed(epoch_seed(seed, 0))
            pool.reset()
            pool.collect_with(kmax)  # warm-up: every worker started, its SUMO and collector built
            for r in range(rounds):
                for k in ks if r % 2 == 0 else ks[::-1]:
                    wall = sims = 0.0
                    for b in range(batches):
                        pool.set_seed(epoch_seed(seed, 1 + r * batches + b))
                        pool.reset()
                        t0 = time.perf_counter()
                        data = pool.collect_with(k)
                        walls[k].append(time.perf_counter() - t0)
                        wall += walls[k][-1]
                        sims += (float(data["next", "sim_steps"].sum()) if envh.group is None else
                                 float(data["next", envh.group, "info", "sim_steps"].amax(-2).sum()))
                    thr[k].append(sims / wall)
                    nodes[k] = pool.node_summary
        finally:
            pool.shutdown()
    finally:
        envh.close()
    rows: list[dict[str, Any]] = []
    for k in ks:
        eff = [t / (k * one) for t, one in zip(thr[k], thr[1])]
        rows.append({"collectors": k, "sim_steps_per_s": statistics.median(thr[k]),
                     "batch_s_median": statistics.median(walls[k]), "nodes": nodes[k],
                     "efficiency": statistics.median(eff), "sim_steps_per_s_rounds": thr[k],
                     "efficiency_rounds": eff})
    at_max = rows[-1]["efficiency"]
    return {"scenario": scenario, "variant": variant, "steps_per_worker": steps_per_worker, "batches": batches,
            "rounds": rounds, "ray": ray_address, "cores": os.cpu_count(), "rows": rows,
            "efficiency_at_max": at_max, "efficiency_at_max_rounds": rows[-1]["efficiency_rounds"],
            "target_efficiency": 0.85, "meets_target": at_max >= 0.85,
            "load_average_1min": {"start": load_start, "end": _load()}}
