"""`tprl soak`: many seeded, randomised episodes of one policy on one scenario, each checked for anything unsafe.

Episode k of a soak seeded S runs the scenario drawn from its `[randomize]` ranges with `draw_episode(sc, S, k)`
(seed `episode_seed(S, k)`), driven by the policy exactly as `tprl evaluate` drives it (`evaluate_episode`).
Each episode is then checked three ways: the World's collisions (ours: SUMO's reports confirmed by our
footprints, and our footprint test), SUMO's own FCD output rebuilt into footprints on the net
(`fcd_check`: collisions and off-road steps), and SUMO's statistics output (its collisions and teleports).

DIR layout (every file written atomically; a killed soak resumes where it stopped)::

    soak.json              the configuration, per-episode results, totals, the unsafe episodes (rewritten as
                           episodes finish)
    episodes/<k>.json      one finished episode's result (what resuming skips)
    episodes/<k>/          an unsafe episode, kept whole: `tprl replay export DIR/episodes/<k> --out BUNDLE`;
                           its scenario.toml is the drawn scenario (`tprl evaluate POLICY --scenario` reruns it);
                           an episode that raised keeps only that (its error is in the result)
    logs/worker_<w>.log    the output of each worker process (with --workers > 1)
    logs/chunk_<k>.log     with --ray: the output of the Ray task (and its child process) that ran the episodes
                           from k on, and the Ray node it ran on

Safe episodes keep only their result: a 1,000-episode soak would otherwise write gigabytes of traces.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.envs.controllers import BASELINES
from tprl_sumo.envs.episode import evaluate_episode
from tprl_sumo.errors import UserError
from tprl_sumo.evaluation.evaluate import make_controller
from tprl_sumo.evaluation.fcd_check import check_fcd
from tprl_sumo.layout import EpisodeDir, read_json
from tprl_sumo.randomize import draw_episode
from tprl_sumo.scenario import Scenario

__all__ = ["SoakConfig", "SoakWorkerError", "soak", "run_soak_episode", "UNSAFE_KEYS", "COUNT_KEYS", "SOAK_FILE"]

SOAK_FILE = "soak.json"
WRITE_EVERY_S = 5.0  # [s] of wall time between rewrites of soak.json while episodes finish
FORMAT = "tprl-soak/1"
#: per-episode counts that make an episode unsafe when > 0 (an episode that raised is unsafe too)
UNSAFE_KEYS = ("collisions", "fcd_collisions", "offroad_steps", "teleports")
#: per-episode counts summed in the totals (`sumo_offnet_steps` is summed where reported, else null).
#: `sumo_collisions` is SUMO's own count; `sumo_unconfirmed_collisions` the part of SUMO's reports that neither
#: our footprints nor SUMO's FCD footprints confirm (SUMO checking an overridden ego where its lane mapping put
#: it: docs/architecture.md, "Known limit"). A confirmed SUMO report is in `collisions`.
COUNT_KEYS = (*UNSAFE_KEYS, "sumo_collisions", "sumo_unconfirmed_collisions", "fcd_overlap_steps",
              "emergency_brakes", "laps_completed", "sim_steps")


class SoakWorkerError(RuntimeError):
    """A worker process of a soak failed (its log says why); the finished episodes are kept for a resume."""


@dataclass(frozen=True)
class SoakConfig:
    """What a soak runs; a resumed soak must match it field by field (`workers` is not part of it)."""

    scenario: str  # resolved path of the scenario file
    scenario_sha256: str  # of its text: an edited file is another soak
    episodes: int
    seed: int
    policy: str  # a baseline name, or the resolved path of a run directory / checkpoint
    laps: int | None  # override of the scenario's ego_laps (None: the scenario's)

    @classmethod
    def make(cls, scenario: str | Path, episodes: int, seed: int, policy: str, laps: int | None) -> SoakConfig:
        """Resolve the arguments of `tprl soak` (a built-in name or a path; a baseline or a run directory)."""
        path = scenario_mod.resolve_path(scenario)
        sc = scenario_mod.load(path)  # validates (ScenarioError, exit 2)
        assert sc.path is not None
        if episodes < 1:
            raise UserError(f"--episodes: must be >= 1 (got {episodes})")
        if laps is not None and laps < 1:
            raise UserError(f"--laps: must be >= 1 (got {laps})")
        if policy not in BASELINES:
            p = Path(policy)
            if not p.exists():
                raise UserError(f"--policy {policy!r}: no such run directory or checkpoint file, and not one of "
                                f"{', '.join(BASELINES)}")
            policy = str(p.resolve())
        digest = hashlib.sha256(sc.path.read_bytes()).hexdigest()
        return cls(scenario=str(sc.path), scenario_sha256=digest, episodes=int(episodes), seed=int(seed),
                   policy=policy, laps=laps)

    def load_scenario(self) -> Scenario:
        """The scenario file with the laps override applied."""
        sc = scenario_mod.load(self.scenario)
        if self.laps is not None:
            sc = replace(sc, episode=replace(sc.episode, ego_laps=self.laps))
        return sc


def _name(index: int) -> str:
    return f"{index:05d}"


def _statistics(path: Path) -> dict[str, int]:
    """SUMO's statistic output: its own collision and teleport counts. (Its `emergencyBraking` count is left out:
    on the oval it counted about one step in three of rule-policy episodes without a brake of ours or a
    collision, so it says nothing about safety here.)"""
    root = ET.parse(path).getroot()
    tele = root.find("teleports")
    safety = root.find("safety")
    return {"sumo_collisions": int(safety.get("collisions", 0)) if safety is not None else 0,
            "teleports": int(tele.get("total", 0)) if tele is not None else 0}


def _offnet_steps(ep: EpisodeDir, metrics: dict[str, Any]) -> int | None:
    """`sumo_offnet_steps` where the episode reports it (metrics, eval.json, the recording's meta.json), summed
    over the egos (it is reported per ego)."""
    for source in (metrics, ep.info, ep.recording.meta):
        data = source if isinstance(source, dict) else (read_json(source) if source.is_file() else {})
        value = data.get("sumo_offnet_steps")
        if value is not None:
            return int(sum(value.values())) if isinstance(value, dict) else int(value)
    return None


def run_soak_episode(cfg: SoakConfig, out: str | Path, index: int) -> dict[str, Any]:
    """Run, check and record episode `index` of the soak `cfg` in DIR `out`; returns its result (also written
    to `out/episodes/<index>.json`). An unsafe episode keeps its episode directory for a replay."""
    episodes = Path(out) / "episodes"
    episodes.mkdir(parents=True, exist_ok=True)
    name = _name(index)
    ep_dir = episodes / name
    for stale in [ep_dir, *episodes.glob(f".{name}.*")]:  # a run killed in this episode
        shutil.rmtree(stale, ignore_errors=True)
    drawn, draw = draw_episode(cfg.load_scenario(), cfg.seed, index)
    stats = episodes / f"{name}.statistics.xml"
    run_sc = replace(drawn, sumo_args=(*drawn.sumo_args, "--statistic-output", str(stats)))
    t0 = time.perf_counter()
    laps = drawn.episode.ego_laps
    head = {"episode": index, "seed": drawn.seed, "draw": draw, "ego_laps": laps,
            "laps_expected": laps * len(drawn.egos) if laps else None}
    try:
        metrics = evaluate_episode(make_controller(cfg.policy, run_sc, "greedy", run_sc.seed), run_sc, ep_dir)
        ep = EpisodeDir(ep_dir)
        fcd = check_fcd(ep.recording.fcd, drawn.net_file, {v.id: (v.length, v.width) for v in drawn.vehicles})
    except UserError:
        raise
    except Exception as exc:  # an episode that crashes is a finding of the soak, not its end
        failure: dict[str, Any] = {
            **head, **dict.fromkeys(COUNT_KEYS, 0), "sumo_offnet_steps": None,
            "error": f"{type(exc).__name__}: {exc}", "unsafe": ["error"], "dir": f"episodes/{name}",
            "wall_time_s": round(time.perf_counter() - t0, 3)}
        stats.unlink(missing_ok=True)
        atomic_write_text(ep_dir / "scenario.toml", scenario_mod.dumps(drawn))
        atomic_write_text(episodes / f"{name}.json", json.dumps(failure, indent=1))
        return failure
    wall = time.perf_counter() - t0
    meta = read_json(ep.recording.meta)
    result: dict[str, Any] = {
        **head,
        "collisions": int(metrics["collisions"]),
        **{k: v for k, v in fcd.as_dict().items() if k != "fcd_steps"},
        **_statistics(stats),
        "emergency_brakes": int(metrics["emergency_brakes"]),
        "sumo_offnet_steps": _offnet_steps(ep, metrics),
        "laps_completed": int(metrics["laps_completed"]), "sim_steps": int(metrics["sim_steps"]),
        "rule_compliance": metrics["rule_compliance"], "commands": metrics["commands"],
        "world_collision_events": meta.get("collisions", []),
        "sumo_unconfirmed_collisions": len(meta.get("sumo_unconfirmed_collisions", [])),
        "sumo_unconfirmed_events": meta.get("sumo_unconfirmed_collisions", []),
        "wall_time_s": round(wall, 3),
        "error": None,
    }
    result["unsafe"] = _unsafe(result)
    stats.unlink(missing_ok=True)
    if result["unsafe"]:
        text = scenario_mod.dumps(drawn)
        atomic_write_text(ep_dir / "scenario.toml", text)
        atomic_write_text(ep.recording.scenario, text)  # the bundle carries what was run, not the file's ranges
        result["dir"] = f"episodes/{name}"
    else:
        shutil.rmtree(ep_dir, ignore_errors=True)
        result["dir"] = None
    atomic_write_text(episodes / f"{name}.json", json.dumps(result, indent=1))
    return result


def _unsafe(result: dict[str, Any]) -> list[str]:
    """Why an episode result is unsafe (empty: it is safe)."""
    return [k for k in UNSAFE_KEYS if result.get(k)] + (["error"] if result.get("error") else [])


def _incomplete(result: dict[str, Any]) -> bool:
    """An episode that ran without error but whose egos did not drive all their laps before `max_time` (not
    unsafe: a stuck or slow ego is a finding of its own, listed apart)."""
    expected = result.get("laps_expected", result.get("ego_laps"))
    if result.get("error") or not expected:
        return False
    return int(result.get("laps_completed") or 0) < int(expected)


def _worker(cfg: dict[str, Any], out: str, indices: list[int]) -> None:
    """A worker process: run its share of the episodes (module level: spawned children pickle it). Started by
    `child_process.start_child`, it ends with the driver, even a SIGKILLed one: a resume must not run its
    episodes a second time at the same moment into the same files. (On Ray, Ray ends a dead driver's tasks and
    with them their children.)"""
    config = SoakConfig(**cfg)
    for k in indices:
        run_soak_episode(config, out, k)


def _results(out: Path, n: int, known: dict[int, dict[str, Any]] | None = None) -> dict[int, dict[str, Any]]:
    """The finished episodes' results in DIR (reading only the files not in `known`)."""
    found = dict(known or {})
    for p in (out / "episodes").glob("*.json"):
        k = int(p.stem) if p.stem.isdigit() else -1
        if 0 <= k < n and k not in found:
            found[k] = read_json(p)
    return found


def summarize(cfg: SoakConfig, results: dict[int, dict[str, Any]], out: Path) -> dict[str, Any]:
    """soak.json's content: configuration, totals, unsafe episodes (with how to replay them), every episode."""
    eps = [{**results[k], "unsafe": _unsafe(results[k])} for k in sorted(results)]
    totals: dict[str, Any] = {k: sum(int(e.get(k) or 0) for e in eps) for k in COUNT_KEYS}
    offnet = [e["sumo_offnet_steps"] for e in eps if e.get("sumo_offnet_steps") is not None]
    totals["sumo_offnet_steps"] = sum(offnet) if offnet and len(offnet) == len(eps) else None
    totals["errors"] = sum(1 for e in eps if e.get("error"))
    rules = sorted({r for e in eps for r in e.get("rule_compliance", {})})
    totals["rule_compliance_min"] = {r: min(e["rule_compliance"][r] for e in eps if r in e.get("rule_compliance", {}))
                                     for r in rules}
    unsafe = [{"episode": e["episode"], "seed": e["seed"], "unsafe": e["unsafe"], "dir": e["dir"],
               "replay": None if e.get("error") else f"tprl replay export {out / e['dir']} --out BUNDLE",
               "error": e.get("error"),
               "rerun": f"tprl evaluate {cfg.policy} --scenario {out / e['dir'] / 'scenario.toml'} "
                        + (f"--laps {e['ego_laps']} " if e.get("ego_laps") else "") + "--out EVAL_DIR"}
              for e in eps if e["unsafe"]]
    incomplete = [{"episode": e["episode"], "seed": e["seed"], "laps_completed": e["laps_completed"],
                   "laps_expected": e.get("laps_expected", e.get("ego_laps")), "draw": e.get("draw")}
                  for e in eps if _incomplete(e)]
    return {
        "format": FORMAT,
        "config": asdict(cfg),
        "complete": len(eps) == cfg.episodes,
        "episodes_done": len(eps),
        "episodes_unsafe": len(unsafe),
        "totals": totals,
        "unsafe_episodes": unsafe,
        "episodes_incomplete": len(incomplete),
        "incomplete_episodes": incomplete,
        "episode_wall_time_s": round(sum(e["wall_time_s"] for e in eps), 3),
        "episodes": eps,
    }


def _open(out: Path, cfg: SoakConfig) -> None:
    """Start DIR, or check that it holds this same soak (a resume)."""
    f = out / SOAK_FILE
    if f.is_file():
        old = read_json(f).get("config", {})
        new = asdict(cfg)
        differ = [k for k in new if old.get(k) != new[k]]
        if differ:
            shown = "; ".join(f"{k}: {old.get(k)!r} there, {new[k]!r} now" for k in differ)
            raise UserError(f"--out {out}: holds a soak with other arguments ({shown}); re-run it with the same "
                            f"arguments to resume, or choose a new directory")
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out}: exists and is not a soak directory (no {SOAK_FILE}); choose a new directory")
    atomic_write_text(f, json.dumps(summarize(cfg, {}, out), indent=1))


def _run_chunk(cfg: dict[str, Any], out: str, indices: list[int], log: str, on_ray: bool) -> tuple[int, float]:
    """Episodes `indices` in one spawned child (one SUMO per process) with its output in `log`; its exit status
    and wall time [s]. Module level: it runs in an executor thread, or as a Ray task on the node Ray chose (which
    it notes in the log)."""
    from tprl_sumo.evaluation.executor import run_logged

    path = Path(log)
    if on_ray:
        import ray

        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as fh:
            fh.write(f"ray node {ray.get_runtime_context().get_node_id()}\n")
    return run_logged(_worker, path, cfg=cfg, out=out, indices=indices)


def _chunks(pending: list[int], slots: int, on_ray: bool) -> list[tuple[str, list[int]]]:
    """The parallel path's jobs as (log name, episodes): locally one child per worker slot (episodes dealt
    round-robin: one process start each); on Ray runs of consecutive episodes, about four per slot, so the
    cluster's faster nodes take more of them and a node that leaves takes at most one run with it."""
    if not on_ray:
        n = min(slots, len(pending))
        return [(f"worker_{w}", pending[w::n]) for w in range(n)]
    size = -(-len(pending) // (4 * slots))
    return [(f"chunk_{_name(pending[i])}", pending[i:i + size]) for i in range(0, len(pending), size)]


def soak(scenario: str | Path, out: str | Path, episodes: int, seed: int, policy: str = "rule",
         workers: int | None = None, laps: int | None = None, progress: bool = True, ray_address: str | None = None,
         cpus_per_job: float | None = None) -> dict[str, Any]:
    """Run (or resume) a soak into DIR `out`; returns soak.json's content.

    `workers` > 1 runs the episodes in that many spawned processes (one SUMO each); with `ray_address` they are
    Ray tasks of `cpus_per_job` CPUs (default 1) anywhere in that cluster, each starting its own child process
    for a run of episodes, `workers` at once (default: as many as the cluster's CPUs allow). DIR must then be
    on a file system every node sees. Either way the results are the same files with the same numbers (an
    episode depends on (seed, k) alone), and a resume may switch between them. A worker process (or Ray task)
    that fails or is lost with its node is retried once for its unfinished episodes; then `SoakWorkerError`.
    """
    from tqdm import tqdm

    from tprl_sumo.evaluation.executor import JobExecutor

    if cpus_per_job is not None and ray_address is None:
        raise UserError(f"--cpus-per-job {cpus_per_job}: only with --ray (a local worker is one process)")
    if cpus_per_job is not None and not cpus_per_job > 0:
        raise UserError(f"--cpus-per-job: must be > 0 (got {cpus_per_job})")
    if workers is not None and workers < 1:
        raise UserError(f"--workers: must be >= 1 (got {workers})")
    cfg = SoakConfig.make(scenario, episodes, seed, policy, laps)
    out = Path(out)
    on_ray = ray_address is not None
    # Ray first: an unreachable cluster is refused before DIR is created
    ex = JobExecutor(workers or 0, ray_address, cpus_per_job or 1.0) if on_ray or (workers or 1) > 1 else None
    _open(out, cfg)
    done = _results(out, cfg.episodes)
    pending = [k for k in range(cfg.episodes) if k not in done]
    last_write = [0.0]

    def write(force: bool = False) -> None:  # soak.json at most every WRITE_EVERY_S: the episode files are the truth
        if force or time.monotonic() - last_write[0] >= WRITE_EVERY_S:
            atomic_write_text(out / SOAK_FILE, json.dumps(summarize(cfg, done, out), indent=1))
            last_write[0] = time.monotonic()

    failed: list[str] = []
    with tqdm(total=cfg.episodes, initial=len(done), unit="episode", desc="soak", disable=not progress) as bar:

        def refresh() -> None:
            nonlocal done
            now = _results(out, cfg.episodes, done)
            if len(now) != len(done):
                bar.update(len(now) - len(done))
                done = now
                write()

        try:
            if ex is None or not pending or (not on_ray and len(pending) <= 1):
                for k in pending:
                    done[k] = run_soak_episode(cfg, out, k)
                    write()
                    bar.update(1)
            else:
                failed = _run_parallel(ex, cfg, out, pending, on_ray, refresh,
                                       lambda: set(_results(out, cfg.episodes, done)))
        finally:
            if ex is not None:
                ex.close()
            done = _results(out, cfg.episodes, done)
            write(force=True)
    if failed:
        raise SoakWorkerError("; ".join(failed) + "; the finished episodes are kept: re-run the same command to "
                              "resume")
    return read_json(out / SOAK_FILE)


def _run_parallel(ex: Any, cfg: SoakConfig, out: Path, pending: list[int], on_ray: bool,
                  refresh: Callable[[], None], finished: Callable[[], set[int]]) -> list[str]:
    """The pending episodes as jobs of `ex` (an `executor.JobExecutor`), `ex.slots` at once, `refresh()` every
    half second; a failed or lost job is retried once for its unfinished episodes. Returns what failed for good."""
    from tprl_sumo.evaluation.executor import result_or_lost

    queue = _chunks(pending, ex.slots, on_ray)
    retried: set[str] = set()
    failed: list[str] = []
    running: dict[Future, tuple[str, list[int]]] = {}
    while queue or running:
        while queue and len(running) < ex.slots:
            name, indices = queue.pop(0)
            log = out / "logs" / f"{name}.log"
            running[ex.submit(_run_chunk, asdict(cfg), str(out), indices, str(log), on_ray)] = (name, indices)
        ready, _ = wait(list(running), timeout=0.5, return_when=FIRST_COMPLETED)
        refresh()
        for fut in ready:
            name, indices = running.pop(fut)
            log = out / "logs" / f"{name}.log"
            rc, _ = result_or_lost(fut, log, (1, 0.0))  # a Ray task lost with its node: like a failed worker
            have = finished()
            left = [k for k in indices if k not in have]
            if not left:  # every episode of it finished (whatever its exit status)
                continue
            if name not in retried:  # once more, for the episodes it did not finish
                retried.add(name)
                if left:
                    queue.insert(0, (name, left))
                continue
            failed.append(f"a soak worker exited with status {rc} (log: {log})")
    refresh()
    return failed
