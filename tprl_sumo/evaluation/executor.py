"""Where the jobs of `tprl reproduce` and the trials of `tprl sweep` run: local threads (each waiting on its own
child process, one SUMO per process) or Ray tasks on a cluster. Either way `submit(fn, *args)` gives a
`concurrent.futures.Future` of `fn(*args)`, so the scheduling loops above do not care which.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from tprl_sumo.child_process import start_child

__all__ = ["JobExecutor", "run_logged", "result_or_lost"]


def run_logged(fn: Callable[..., Any], log: Path, **kwargs: Any) -> tuple[int, float]:
    """`fn(**kwargs)` in a spawned child with its output appended to `log` after a `$ fn k=v ...` line; its
    exit status (`child_process`) and wall time [s]."""
    t0 = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as fh:
        fh.write(f"$ {fn.__name__} " + " ".join(f"{k}={v}" for k, v in kwargs.items()) + "\n")
    rc = start_child(fn, log=log, **kwargs).wait()
    return rc, time.perf_counter() - t0


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """`fn(*args)` as a Ray task: it still starts its own child process (one SUMO per process) on the node Ray
    chose; the files it writes must be on a file system every node sees."""
    return fn(*args)


class JobExecutor:
    """`slots` jobs at once, locally (threads) or as Ray tasks of `cpus_per_job` CPUs each.

    `workers` = 0: as many slots as cores (at most 8) locally, or as the cluster's CPUs allow on Ray. `fn` must
    be a picklable module-level function; on Ray its arguments and result travel by pickle too.
    """

    def __init__(self, workers: int, ray_address: str | None, cpus_per_job: float) -> None:
        self.ray = ray_address is not None
        if self.ray:
            import ray

            from tprl_sumo.agents.rollout_workers import connect_ray

            connect_ray(ray_address)  # type: ignore[arg-type]
            self._task = ray.remote(num_cpus=cpus_per_job, max_retries=0)(_call)
            self.slots = workers or max(1, int(ray.cluster_resources().get("CPU", 1) // cpus_per_job))
            self._pool = None
        else:
            self.slots = workers or max(1, min(os.cpu_count() or 1, 8))
            self._pool = ThreadPoolExecutor(max_workers=self.slots)

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        if self._pool is not None:
            return self._pool.submit(fn, *args)
        return self._task.remote(fn, *args).future()

    def close(self) -> None:
        """Wait for the local jobs (a Ray task is not waited for: it belongs to the cluster)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)


def result_or_lost(fut: Future, log: Path, lost: Any) -> Any:
    """A finished job's result, or `lost` when it raised (a Ray task lost with its node), noted in its log."""
    try:
        return fut.result()
    except Exception as exc:
        with log.open("a") as fh:
            fh.write(f"job lost: {exc}\n")
        return lost
