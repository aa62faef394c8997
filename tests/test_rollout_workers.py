"""Rollout workers (issue 14): K processes, local or Ray actors, each with its own SUMO (real SUMO, real Ray).

The same seed and K give the same metrics.csv (all but the timing and placement columns) locally and on a
2-node Ray cluster; a worker killed mid-epoch is replaced and the epoch's metrics equal an uninterrupted run's;
resume works with collectors.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.metrics_log import PLACEMENT_COLUMNS, TIME_COLUMNS
from tprl_sumo.agents.training import train
from tprl_sumo.errors import UserError
from tprl_sumo.layout import RunDir, read_csv_rows

pytestmark = pytest.mark.slow


def config(**over) -> TrainConfig:
    base = {"env.scenario": "oval_train", "run.steps_per_epoch": 1200, "run.epochs": 2, "env.max_episode_time": 20.0,
            "run.progress": False, "run.tensorboard": False, "run.collectors": 2}
    base.update(over)
    return TrainConfig().with_overrides(base)


def metrics(run: Path) -> list[dict[str, str]]:
    drop = TIME_COLUMNS + PLACEMENT_COLUMNS
    return [{k: v for k, v in r.items() if k not in drop} for r in read_csv_rows(RunDir(run).metrics)]


def nodes(run: Path) -> list[str]:
    return [r["collector_nodes"] for r in read_csv_rows(RunDir(run).metrics)]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "run"
    train(config(), out)
    return out


def test_local_collectors_are_reproducible_and_say_where_they_ran(local_run, tmp_path):
    train(config(), tmp_path / "again")
    assert metrics(tmp_path / "again") == metrics(local_run)
    assert nodes(local_run) == ["local", "local"]
    info = json.loads(RunDir(local_run).collectors.read_text())
    assert [w["index"] for w in info["workers"]] == [0, 1] and info["ray"] is False
    rows = read_csv_rows(RunDir(local_run).metrics)
    assert int(rows[0]["env_steps"]) % 2 == 0  # the epoch's steps are split evenly between the 2 workers


def test_resume_with_collectors_equals_the_straight_run(local_run, tmp_path):
    out = tmp_path / "run"
    train(config(**{"run.epochs": 1}), out)
    train(config(), out, resume=True)
    assert metrics(out) == metrics(local_run)


def test_ddqn_with_collectors_runs_its_chunks(tmp_path):
    train(config(**{"run.algo": "ddqn", "env.variant": "no-skip", "run.epochs": 1, "ddqn.collect_sim_steps": 600}),
          tmp_path / "run")
    assert len(read_csv_rows(RunDir(tmp_path / "run").metrics)) == 1


def test_config_errors():
    with pytest.raises(UserError, match="run.ray"):
        TrainConfig().with_overrides({"run.ray": "auto"})
    with pytest.raises(UserError, match="env.workers"):
        TrainConfig().with_overrides({"run.collectors": 2, "env.workers": 2})


def _kill_a_worker_mid_epoch(out: Path, after_s: float) -> dict:
    """Wait until the workers of `out` are up, then SIGKILL worker 1 `after_s` later (during collection)."""
    seen: dict = {}
    path = RunDir(out).collectors
    for _ in range(3000):  # (Ray actors importing torch and SUMO on a loaded 2-core machine: up to minutes)
        if path.is_file():
            break
        time.sleep(0.1)
    else:
        seen["error"] = f"{path} was not written within 300 s"
        return seen
    info = json.loads(path.read_text())
    time.sleep(after_s)
    pid = info["workers"][1]["pid"]
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:  # the epoch was over before the kill: the test says so instead of passing
        seen["gone"] = pid
        return seen
    seen["killed"] = pid
    return seen


@pytest.mark.parametrize("on_ray", [False, True], ids=["local", "ray"])
def test_a_worker_killed_mid_epoch_is_replaced_and_the_metrics_do_not_change(on_ray, request, tmp_path):
    # (8,000 steps: ~2 s of collection per worker, so that the kill 0.3 s after the workers are up lands in it)
    over = {"env.variant": "no-skip", "run.steps_per_epoch": 8000, "run.epochs": 1}
    if on_ray:
        over["run.ray"] = request.getfixturevalue("ray_cluster").address
    cfg = config(**over)
    ref = tmp_path / "ref"
    train(cfg, ref)
    out = tmp_path / "killed"
    result: dict = {}
    killer = threading.Thread(target=lambda: result.update(_kill_a_worker_mid_epoch(out, 0.3)))
    killer.start()
    train(cfg, out)
    killer.join()
    assert "killed" in result, f"no worker was killed mid-epoch: {result}"
    after = json.loads(RunDir(out).collectors.read_text())
    assert after["workers"][1]["pid"] != result["killed"]  # a new process took its place
    assert metrics(out) == metrics(ref)


def test_on_a_two_node_ray_cluster_the_metrics_equal_the_local_run(ray_cluster, local_run, tmp_path):
    cluster = ray_cluster
    out = tmp_path / "ray"
    train(config(**{"run.ray": cluster.address}), out)
    assert metrics(out) == metrics(local_run)
    for row_nodes in nodes(out):
        assert len(row_nodes.split(";")) == 2 and "local" not in row_nodes  # both nodes took part
    info = json.loads(RunDir(out).collectors.read_text())
    assert info["ray"] is True and len({w["node"] for w in info["workers"]}) == 2


def test_a_node_that_leaves_mid_epoch_is_replaced_and_the_metrics_do_not_change(ray_cluster, tmp_path):
    """A third node joins; of the 2 workers SPREAD over the 3 nodes (1 CPU each) at least one is off the head
    node; that node is removed (its processes killed, no graceful drain) during the epoch's collection. The
    worker is replaced on the node left free, and the epoch's metrics equal those of an uninterrupted local run."""
    cluster = ray_cluster
    # (8,000 steps: ~2 s of collection per worker, so that the kill 0.3 s after the workers are up lands in it)
    over = {"env.variant": "no-skip", "run.steps_per_epoch": 8000, "run.epochs": 1}
    ref = tmp_path / "ref"
    train(config(**over), ref)
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    out = tmp_path / "ray"
    seen: dict = {}

    def remove_a_workers_node() -> None:
        path = RunDir(out).collectors
        t0 = time.monotonic()
        while not path.is_file():
            if time.monotonic() - t0 > 300:
                return
            time.sleep(0.1)
        workers = json.loads(path.read_text())["workers"]
        head = cluster.head_node.node_id
        victim = next(w for w in workers if w["node"] != head)
        node = next(n for n in cluster.worker_nodes if n.node_id == victim["node"])
        time.sleep(0.3)  # into the collection (see the comment on `over`)
        seen.update(worker=victim, removed_at=time.monotonic())
        cluster.remove_node(node, allow_graceful=False)

    remover = threading.Thread(target=remove_a_workers_node)
    remover.start()
    try:
        train(config(**over, **{"run.ray": cluster.address}), out)
        seen["train_done"] = time.monotonic()
    finally:
        remover.join()
        for extra in list(cluster.worker_nodes)[1:]:  # back to the fixture's 2 nodes, whichever of them left
            cluster.remove_node(extra)
    assert "worker" in seen, "the workers' collectors.json never appeared"
    i, gone = seen["worker"]["index"], seen["worker"]["node"]
    after = json.loads(RunDir(out).collectors.read_text())["workers"]
    assert after[i]["node"] != gone and after[i]["pid"] != seen["worker"]["pid"]  # a new worker elsewhere
    assert gone not in nodes(out)[0] and len(nodes(out)[0].split(";")) == 2
    assert metrics(out) == metrics(ref)


def test_a_batch_lost_with_its_node_counts_as_a_lost_worker(ray_cluster):
    """The race the test above may miss: a worker finished its batch, and its node leaves before the learner
    fetched it (a batch is big enough to stay in that node's object store). Ray raises ObjectLostError there,
    not RayActorError; `ray_result` must report it as a lost worker, to be replaced."""
    import numpy as np
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from tprl_sumo.agents.rollout_workers import _WorkerDied, ray_result

    cluster = ray_cluster
    node = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    try:
        ray.init(address=cluster.address, log_to_driver=False) if not ray.is_initialized() else None

        @ray.remote(num_cpus=1, max_restarts=0)
        class Batch:
            def get(self):
                return np.zeros(1_000_000)  # 8 MB: in the node's object store

        actor = Batch.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node.node_id, soft=False)).remote()
        ref = actor.get.remote()
        ray.wait([ref], fetch_local=False)  # done on its node, not fetched here
    finally:
        cluster.remove_node(node, allow_graceful=False)
    with pytest.raises(_WorkerDied, match="ObjectLostError|ObjectReconstructionFailedError"):
        ray_result(ref, timeout=120)


def test_a_worker_no_node_can_take_stops_the_run_with_a_clear_error(ray_cluster, tmp_path, monkeypatch):
    """A node with a worker leaves a cluster without a free CPU: the replacement cannot be placed, and the
    training stops with RolloutWorkerLost after RESTART_TIMEOUT_S instead of waiting for ever. Ray takes a moment
    to see a killed raylet as dead; a replacement it schedules onto the leaving node in that moment dies with it
    (ActorDiedError): the same stop, with that reason."""
    from tprl_sumo.agents import rollout_workers
    from tprl_sumo.agents.rollout_workers import RolloutWorkerLost

    cluster = ray_cluster
    out = tmp_path / "ray"

    def remove_the_other_node() -> None:
        _wait_for(RunDir(out).collectors, timeout=300)  # the workers are up: from now on, wait 10 s at most
        monkeypatch.setattr(rollout_workers, "RESTART_TIMEOUT_S", 10.0)
        time.sleep(0.3)  # into the epoch's batch (20,000 steps a worker: ~10 s on an idle core)
        cluster.remove_node(next(iter(cluster.worker_nodes)), allow_graceful=False)  # it has a worker: 1 CPU each

    remover = threading.Thread(target=remove_the_other_node)
    remover.start()
    try:
        with pytest.raises(RolloutWorkerLost, match=r"could not be restarted: (no answer from the Ray actor within "
                                                   r"10 s|Ray actor \(ActorDiedError\))"):
            train(config(**{"env.variant": "no-skip", "run.steps_per_epoch": 40000, "run.epochs": 1,
                             "run.ray": cluster.address}), out)
    finally:
        remover.join()
        if not cluster.worker_nodes:  # the fixture's 2 nodes again
            cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()


def _wait_for(path: Path, timeout: float = 600.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(path)
        time.sleep(0.2)


def test_reproduce_on_ray_is_resumable_after_the_driver_is_killed(ray_cluster, tmp_path):
    """A tiny grid (2 trainings + their evaluations, and the references) as Ray tasks; the driver is killed
    after the first job; the same command finishes the rest and gives the local run's numbers."""
    import subprocess
    import sys

    from tprl_sumo.evaluation.reproduce import reproduce

    sel = {"algos": ["ppo"], "variants": ["tprl", "tprl-mean"]}
    local = reproduce("tiny", tmp_path / "local", workers=2, progress=False, **sel)
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "tprl_sumo.cli", "reproduce", "--budget", "tiny", "--out", str(out), "--algos",
           "ppo", "--variants", "tprl", "tprl-mean", "--ray", ray_cluster.address]
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(out / "evals" / "rule" / "metrics.json")  # one job done: kill the driver mid-grid
    finally:
        driver.kill()
        driver.wait()
    assert not (out / "summary.json").exists()
    summary = reproduce("tiny", out, progress=False, ray_address=ray_cluster.address, **sel)
    assert summary["finished"] == summary["jobs"] == local["jobs"] and not summary["failed"]
    assert len(summary["job_s"]) < summary["jobs"]  # the finished job was not run again
    for ev in sorted((tmp_path / "local" / "evals").iterdir()):
        assert json.loads((out / "evals" / ev.name / "metrics.json").read_text()) == \
            json.loads((ev / "metrics.json").read_text()), ev.name


def test_bench_scale_reports_throughput_and_efficiency():
    from tprl_sumo.bench.scale import bench_scale

    res = bench_scale(max_collectors=2, steps_per_worker=300, rounds=3)
    assert [r["collectors"] for r in res["rows"]] == [1, 2]
    assert res["rows"][0]["efficiency"] == 1.0 and all(r["sim_steps_per_s"] > 0 for r in res["rows"])
    assert res["rows"][1]["nodes"] == "local"
    two = res["rows"][1]
    assert len(two["efficiency_rounds"]) == len(two["sim_steps_per_s_rounds"]) == 3
    assert res["efficiency_at_max"] == two["efficiency"] == sorted(two["efficiency_rounds"])[1]  # the median
    assert res["efficiency_at_max_rounds"] == two["efficiency_rounds"]
