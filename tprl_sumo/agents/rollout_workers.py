"""Rollout workers: K processes, local or Ray actors anywhere in a cluster, each with its own SUMO.

libsumo runs one simulation per process, so the unit of scale is a process. Each worker builds the training
env from the run's config (one ego -> the single-agent env, several -> the multi-agent one), holds a copy of
the acting policy and, asked for a batch, collects `frames / K` env steps with the trainer's own collector
(`make_collector`). The learner stays in the trainer's process: before every batch it sends the policy's
weights, and it stacks the K batches into one [K, T] batch (the layout of TorchRL's ParallelEnv).

Seeds: worker k's env reset of epoch e and its acting RNG are drawn from (seed, e, k, batch of the epoch)
(`seeding.worker_seed`), not from a process's history. So the same seed and K give the same batches, and the
same metrics, whether the workers are local processes or Ray actors on one node or many, and a worker that
dies mid-epoch is replaced by a new one that replays the epoch's earlier batches with the weights they had and
then redoes the lost one: the epoch's data equals that of an uninterrupted run. A worker is lost when its
process dies, when its Ray node leaves the cluster, or when its finished batch is lost with that node before
the learner fetched it (`ray_result`). Each worker may be replaced once per epoch; a second loss, or a
replacement that no node takes within `RESTART_TIMEOUT_S`, raises `RolloutWorkerLost` (the run directory
keeps its last checkpoint).

`RolloutWorkers` has the interface the trainers use of TorchRL's `Collector` (`set_seed`, `reset`,
iteration, `update_policy_weights_`, `shutdown`), so PPO and DDQN take it in place of one.
"""

from __future__ import annotations

import contextlib
import io
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.direct_collector import make_collector
from tprl_sumo.agents.env_handle import EnvHandle
from tprl_sumo.agents.seeding import worker_seed
from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.errors import UserError
from tprl_sumo.layout import RunDir

__all__ = ["RolloutWorker", "RolloutWorkers", "RolloutWorkerLost", "check_ray_address", "connect_ray",
           "build_collector", "collector_nodes", "ray_result", "LOCAL_NODE", "RESTART_TIMEOUT_S", "RAY_PROBE_TIMEOUT_S"]

LOCAL_NODE = "local"


#: builds the acting policy from an env handle and the config (the trainer's and each worker's own copy)
PolicyFactory = Callable[[EnvHandle, TrainConfig], torch.nn.Module]


class RolloutWorkerLost(UserError):
    """A rollout worker died twice in one epoch (or could not be restarted)."""


# ------------------------------------------------------------------------------------------------ the worker
class RolloutWorker:
    """One rollout worker's state, inside its own process: the env, the policy copy, the collector."""

    def __init__(self, config: dict[str, Any], index: int, policy_factory: PolicyFactory, on_ray: bool = False) -> None:
        from tprl_sumo.agents.env_handle import build_env
        from tprl_sumo.agents.training_run import PolicyTimer

        cfg = TrainConfig.from_dict(config).with_overrides({"env.workers": 1, "run.collectors": 0, "run.ray": "",
                                                            "run.progress": False})
        torch.set_num_threads(1)
        self.cfg, self.index = cfg, index
        self.envh = build_env(cfg)
        self.policy = policy_factory(self.envh, cfg)
        self.timer = PolicyTimer(self.policy)
        self.collector: Any = None
        self.batches: Iterator[TensorDictBase] | None = None
        self.node = _ray_node_id() if on_ray else LOCAL_NODE

    def info(self) -> dict[str, Any]:
        """Where this worker runs: its process id and node (a Ray node id, or 'local')."""
        return {"pid": os.getpid(), "node": self.node, "index": self.index}

    def collect(self, weights: bytes, frames: int, reset_seed: int | None, rng_seed: int) -> dict[str, Any]:
        """One batch of `frames` env steps acted on by the policy with `weights` (its state_dict, saved by
        torch): from a fresh reset seeded `reset_seed` when given, else continuing. The acting RNG is seeded
        `rng_seed` first. Returns the batch and the worker's env and policy seconds."""
        self.policy.load_state_dict(torch.load(io.BytesIO(weights), weights_only=True))
        if self.collector is None:
            self.collector = make_collector(self.envh, self.policy, frames, self.cfg.run.collector)
            self.batches = iter(self.collector)
        torch.manual_seed(rng_seed)
        meter = self.envh.meter
        meter.env_s, self.timer.s = 0.0, 0.0
        if reset_seed is not None:
            self.collector.set_seed(int(reset_seed))
            self.collector.reset()
        assert self.batches is not None
        data = next(self.batches).clone()
        return {"data": data, "env_s": meter.env_s, "policy_s": self.timer.s, "node": self.node}

    def close(self) -> None:
        with contextlib.suppress(Exception):
            if self.collector is not None:
                self.collector.shutdown()
        self.envh.close()


def _ray_node_id() -> str:
    import ray

    return str(ray.get_runtime_context().get_node_id())


# ------------------------------------------------------------------------------- local worker processes
def _serve(conn, config: dict[str, Any], index: int, factory: PolicyFactory) -> None:
    """A local worker process: build the worker, then answer (method, args) requests until told to stop."""
    from tprl_sumo.agents.signals import ignore_sigint

    ignore_sigint()
    worker = RolloutWorker(config, index, factory)
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            method, args = msg
            try:
                conn.send(("ok", getattr(worker, method)(*args)))
            except Exception as exc:  # reported to the learner, which raises it there
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        worker.close()


class _LocalHandle:
    """A worker in a spawned local process, called over a pipe."""

    def __init__(self, config: dict[str, Any], index: int, factory: PolicyFactory) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, config, index, factory), daemon=True,
                                name=f"tprl-rollout-{index}")
        self.proc.start()
        child.close()

    def submit(self, method: str, *args: Any) -> None:
        try:
            self.conn.send((method, args))
        except (OSError, ConnectionError):
            pass  # the process is gone: result() reports it

    def result(self, timeout: float | None = None) -> Any:
        if timeout is not None and not self.conn.poll(timeout):
            raise _WorkerDied(f"no answer from local process {self.proc.pid} within {timeout:.0f} s")
        if not self.proc.is_alive() and not self.conn.poll():
            raise _WorkerDied(f"local process {self.proc.pid} (exit {self.proc.exitcode})")
        try:
            status, value = self.conn.recv()
        except (EOFError, OSError, ConnectionError) as exc:
            raise _WorkerDied(f"local process {self.proc.pid} ({exc.__class__.__name__})") from exc
        if status != "ok":
            raise RuntimeError(f"rollout worker failed: {value}")
        return value

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.send(None)
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()


class _RayHandle:
    """A worker as a Ray actor (1 CPU, spread over the cluster's nodes)."""

    def __init__(self, config: dict[str, Any], index: int, factory: PolicyFactory) -> None:
        import ray

        actor_cls = ray.remote(num_cpus=1, max_restarts=0)(RolloutWorker)
        self.actor = actor_cls.options(scheduling_strategy="SPREAD").remote(config, index, factory, True)
        self.ref: Any = None

    def submit(self, method: str, *args: Any) -> None:
        self.ref = getattr(self.actor, method).remote(*args)

    def result(self, timeout: float | None = None) -> Any:
        return ray_result(self.ref, timeout)

    def close(self) -> None:
        import ray

        with contextlib.suppress(Exception):
            ray.get(self.actor.close.remote(), timeout=10)
        with contextlib.suppress(Exception):
            ray.kill(self.actor)


class _WorkerDied(Exception):
    pass


#: [s] a replacement worker must be up within this (a cluster with no free CPU would leave it pending for ever)
RESTART_TIMEOUT_S = 600.0


def ray_result(ref: Any, timeout: float | None = None) -> Any:
    """The value of a rollout actor's call, or `_WorkerDied` when the actor is gone (killed, or its node left)
    or when its result was lost with its node before the learner fetched it (`ObjectLostError`: a batch is
    large enough to live in the worker node's object store). `timeout` [s]: `_WorkerDied` after that long."""
    import ray

    try:
        return ray.get(ref, timeout=timeout)
    except (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError) as exc:
        raise _WorkerDied(f"Ray actor ({exc.__class__.__name__})") from exc
    except ray.exceptions.GetTimeoutError as exc:
        raise _WorkerDied(f"no answer from the Ray actor within {timeout:.0f} s: no node with a free CPU took it "
                          f"(the cluster needs one CPU per collector)") from exc


#: [s] how long `check_ray_address` waits for a TCP connection to the cluster's HOST:PORT
RAY_PROBE_TIMEOUT_S = 10.0


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a `--ray` address that names one: HOST:PORT, [IPv6]:PORT, ray://HOST:PORT, or 'auto' with
    RAY_ADDRESS set (what Ray then joins); None for 'local', a bare 'auto' (Ray finds its own cluster) and what
    does not parse (Ray's own error names it)."""
    if address == "auto":
        address = os.environ.get("RAY_ADDRESS") or "auto"
    if address in ("auto", "local"):
        return None
    host, sep, port = address.split("://", 1)[-1].rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return host, int(port)


def check_ray_address(address: str) -> None:
    """Refuse (`UserError` naming --ray) an address where nothing accepts a TCP connection within
    `RAY_PROBE_TIMEOUT_S`. `ray.init` would retry its GCS connection there for minutes (20 attempts of up to
    40 s each in Ray 2.x; more than 200 s measured for a closed port) and has no option to shorten that. Cheap
    (no Ray import): callers run it before they write anything, `connect_ray` again before `ray.init`."""
    import socket

    target = _host_port(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=RAY_PROBE_TIMEOUT_S).close()
    except OSError as exc:
        raise UserError(f"--ray: no Ray cluster at {address} (a TCP connection to {target[0]}:{target[1]} failed "
                        f"within {RAY_PROBE_TIMEOUT_S:.0f} s: {exc}); start one there (ray start --head), or use "
                        f"--ray local for one on this machine") from exc


def connect_ray(address: str) -> None:
    """Join the Ray cluster at `address` ('auto': the running one; 'local': start one here; HOST:PORT); an
    address with nothing listening fails within `RAY_PROBE_TIMEOUT_S` (`check_ray_address`)."""
    try:
        import ray
    except ImportError as exc:
        raise UserError("--ray: Ray is not installed; pip install 'tprl-sumo[ray]' (or pip install ray)") from exc
    if ray.is_initialized():
        return
    check_ray_address(address)
    try:
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise UserError(f"--ray: cannot connect to a Ray cluster at {address!r}: {exc}") from exc


# --------------------------------------------------------------------------------------------- the pool
class RolloutWorkers:
    """K rollout workers acting for the learner (see the module docstring); a drop-in for `Collector`."""

    def __init__(self, cfg: TrainConfig, envh: EnvHandle, policy: torch.nn.Module, frames_per_batch: int,
                 policy_factory: PolicyFactory, ray_address: str | None = None,
                 info_path: Path | None = None) -> None:
        self.k = cfg.run.collectors
        self.cfg = cfg
        self.config = cfg.to_dict()
        self.envh = envh
        self.policy = policy
        self.factory = policy_factory
        self.frames = frames_per_batch // self.k  # frames_per_epoch rounds to a multiple of K
        self.on_ray = ray_address is not None
        if self.on_ray:
            connect_ray(ray_address)  # type: ignore[arg-type]
        self._epoch_seed: int | None = None
        self._epoch = 0
        self._batch_in_epoch = 0
        self._history: list[bytes] = []  # the weights (state_dict) of each earlier batch of this epoch
        self._replaced_this_epoch: set[int] = set()
        self.handles: list[Any] = [self._start(i) for i in range(self.k)]
        self.info_path = info_path
        self.infos = [self._first_info(i) for i in range(self.k)]
        self.nodes: list[str] = [inf["node"] for inf in self.infos]
        self._write_infos()

    @property
    def node_summary(self) -> str:
        """The distinct nodes of the last batch's workers, ';'-joined ('local' for local processes)."""
        return ";".join(sorted(set(self.nodes)))

    def _write_infos(self) -> None:
        if self.info_path is not None:
            atomic_write_text(self.info_path, json.dumps({"ray": self.on_ray, "workers": self.infos}, indent=1))

    # ------------------------------------------------------------------------------------ Collector API
    def set_seed(self, seed: int) -> None:
        """The seed of the next reset: the epoch's seed; each worker's is derived from it and its index."""
        self._epoch_seed = int(seed)

    def reset(self) -> None:
        """The next batch starts from fresh resets (a new epoch)."""
        self._epoch += 1
        self._batch_in_epoch = 0
        self._history = []
        self._replaced_this_epoch = set()

    def update_policy_weights_(self) -> None:
        """Nothing to do here: every batch sends the learner's current weights."""

    def shutdown(self) -> None:
        for h in self.handles:
            h.close()
        self.handles = []

    def __iter__(self) -> Iterator[TensorDictBase]:
        while True:
            yield self._collect(self.k)

    def collect_with(self, k: int) -> TensorDictBase:
        """One batch from the first `k` workers alone, [k, T] (the others idle): `tprl bench scale` times 1..K
        workers on one pool, so that no pool starts between its measurements."""
        if not 1 <= k <= self.k:
            raise ValueError(f"k must be in 1..{self.k} (got {k})")
        return self._collect(k)

    # ----------------------------------------------------------------------------------------- internals
    def _start(self, i: int) -> Any:
        return (_RayHandle if self.on_ray else _LocalHandle)(self.config, i, self.factory)

    def _first_info(self, i: int) -> dict[str, Any]:
        self.handles[i].submit("info")
        try:
            return self.handles[i].result(timeout=RESTART_TIMEOUT_S)
        except _WorkerDied as exc:
            self.shutdown()
            raise RolloutWorkerLost(f"rollout worker {i} did not start: {exc}") from exc

    def _call(self, i: int, method: str, *args: Any) -> Any:
        self.handles[i].submit(method, *args)
        return self.handles[i].result()

    def _weights(self) -> bytes:
        buf = io.BytesIO()
        torch.save(self.policy.state_dict(), buf)
        return buf.getvalue()

    def _seeds(self, i: int, b: int) -> tuple[int | None, int]:
        base = self._epoch_seed if self._epoch_seed is not None else self.cfg.run.seed
        reset = worker_seed(base, i, 0, "env") if b == 0 else None
        return reset, worker_seed(base, i, b, "act")

    def _collect(self, k: int) -> TensorDictBase:
        """A batch of the first k workers (all K in training)."""
        b = self._batch_in_epoch
        state = self._weights()
        results: list[Any] = [None] * k
        for i in range(k):  # all workers collect at once
            reset, rng = self._seeds(i, b)
            self.handles[i].submit("collect", state, self.frames, reset, rng)
        for i in range(k):
            try:
                results[i] = self.handles[i].result()
            except _WorkerDied as exc:
                results[i] = self._replace_and_redo(i, b, state, str(exc))
        self._history.append(state)
        self._batch_in_epoch += 1
        meter = self.envh.meter
        meter.env_s += sum(r["env_s"] for r in results)
        meter.policy_s += sum(r["policy_s"] for r in results)
        self.nodes = [r["node"] for r in results]
        data = torch.stack([r["data"] for r in results])
        if meter.on_batch is not None:
            meter.on_batch(data)
        return data

    def _replace_and_redo(self, i: int, b: int, state: bytes, why: str) -> dict[str, Any]:
        """Worker i died: start a new one, replay this epoch's earlier batches, redo batch b."""
        if i in self._replaced_this_epoch:
            raise RolloutWorkerLost(f"rollout worker {i} died twice in epoch {self._epoch} ({why}); the run "
                                    f"directory holds the last finished epoch: resume it with --resume")
        self._replaced_this_epoch.add(i)
        with contextlib.suppress(Exception):
            self.handles[i].close()
        t0 = time.perf_counter()
        self.handles[i] = self._start(i)
        try:
            self.handles[i].submit("info")
            self.infos[i] = self.handles[i].result(timeout=RESTART_TIMEOUT_S)
        except _WorkerDied as exc:
            raise RolloutWorkerLost(f"rollout worker {i} died in epoch {self._epoch} ({why}) and could not be "
                                    f"restarted: {exc}; the run directory holds the last finished epoch: resume "
                                    f"it with --resume") from exc
        self._write_infos()
        try:
            for bb, weights in enumerate([*self._history, state]):  # the earlier batches, then the lost one
                reset, rng = self._seeds(i, bb)
                out = self._call(i, "collect", weights, self.frames, reset, rng)
        except _WorkerDied as exc:
            raise RolloutWorkerLost(f"rollout worker {i} died again while redoing epoch {self._epoch}: {exc}") \
                from exc
        out["redone_s"] = time.perf_counter() - t0
        return out


def build_collector(cfg: TrainConfig, envh: EnvHandle, policy: torch.nn.Module, frames_per_batch: int,
                    run: RunDir | None = None, policy_factory: PolicyFactory | None = None):
    """The trainers' collector: K rollout workers (`run.collectors`, on Ray with `run.ray`; where they run is
    written to RUN_DIR/collectors.json), else `make_collector` in the trainer's process."""
    if cfg.run.collectors:
        if policy_factory is None:
            raise ValueError("rollout workers need the policy factory (they build their own copy)")
        return RolloutWorkers(cfg, envh, policy, frames_per_batch, policy_factory, cfg.run.ray or None,
                              run.collectors if run is not None else None)
    return make_collector(envh, policy, frames_per_batch, cfg.run.collector)


def collector_nodes(collector: Any) -> str:
    """The `collector_nodes` metrics column: the rollout workers' distinct nodes, or 'local'."""
    return collector.node_summary if isinstance(collector, RolloutWorkers) else LOCAL_NODE
