"""`tprl reproduce`: the paper's comparison end to end, resumable and parallel over the cores.

PPO and Double DQN x {no-skip, period-skip, tprl, tprl-mean} x seeds, trained on the oval, each evaluated on
the crossroad, plus the rule-based and keep-lane references, then `tprl report`. Every job is a library call
(`agents.training`, `evaluation.evaluate`) in its own child process (one SUMO per process) with its log in
OUT/logs/. Re-running the same command continues: finished jobs are skipped, interrupted trainings resume
from their last checkpoint. A job's process ends with the driver, also a SIGKILLed one (on Linux,
`child_process.start_child`), so a resume never runs a job beside its orphan.

OUT/runs/<algo>_<variant>_s<seed>/   training run directories
OUT/evals/<algo>_<variant>_s<seed>/  evaluations with greedy commands (argmax)
OUT/evals/<algo>_<variant>_s<seed>_sampled/  the same with commands sampled from the policy
OUT/evals/rule, OUT/evals/keep       references
OUT/report/                          figures + results.md
"""

from __future__ import annotations

import json
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tprl_sumo.agents.config import ALGOS
from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.errors import UserError
from tprl_sumo.evaluation.executor import JobExecutor, result_or_lost, run_logged
from tprl_sumo.layout import EpisodeDir, RunDir
from tprl_sumo.scenario import TEST_SCENARIO, TRAIN_SCENARIO

__all__ = ["BUDGETS", "Budget", "reproduce", "plan_jobs"]



@dataclass(frozen=True)
class Budget:
    """How much training and testing one reproduction gets."""

    epochs: int
    steps_per_epoch: int  # simulation steps
    seeds: tuple[int, ...]
    eval_laps: int
    train_scenario: str = TRAIN_SCENARIO  # a built-in scenario name or a path
    test_scenario: str = TEST_SCENARIO


BUDGETS = {
    # fits in 2 hours on 2 cores (docs/results.md has the measured wall time)
    "small": Budget(epochs=6, steps_per_epoch=20000, seeds=(0, 1, 2), eval_laps=5),
    # the paper's scale of training
    "paper": Budget(epochs=100, steps_per_epoch=20000, seeds=(0, 1, 2), eval_laps=10),
    # a minutes-long smoke run of the whole pipeline (tests, CI)
    "tiny": Budget(epochs=1, steps_per_epoch=1200, seeds=(0,), eval_laps=1),
}


@dataclass
class Job:
    """One training or evaluation of the grid: `kwargs` of `run_train_job` / `evaluation.evaluate`."""

    name: str
    kind: str  # train | evaluate
    kwargs: dict[str, Any]
    out: Path
    needs: str | None = None  # name of the job that must finish first

    def done(self, budget: Budget) -> bool:
        if self.kind == "evaluate":
            return EpisodeDir(self.out).metrics.is_file()
        return RunDir(self.out).is_finished(budget.epochs)


def plan_jobs(budget: Budget, out: Path, algos=ALGOS, variants=VARIANTS) -> list[Job]:
    """Every training, evaluation and reference job of a reproduction, in dependency order."""
    jobs: list[Job] = []
    for ref in ("rule", "keep"):
        ev = out / "evals" / ref
        jobs.append(Job(f"eval_{ref}", "evaluate", dict(policy=ref, scenario_path=budget.test_scenario,
                                                        laps=budget.eval_laps, out_dir=str(ev)), ev))
    for algo in algos:
        for variant in variants:
            for seed in budget.seeds:
                name = f"{algo}_{variant}_s{seed}"
                run = out / "runs" / name
                jobs.append(Job(f"train_{name}", "train",
                                dict(scenario=budget.train_scenario, algo=algo, variant=variant, seed=seed,
                                     epochs=budget.epochs, steps_per_epoch=budget.steps_per_epoch, out=str(run)),
                                run))
                # greedy (the deployed controller) and sampled (as in training; what Spinning Up's test tool does)
                for actions, suffix in (("greedy", ""), ("sample", "_sampled")):
                    ev = out / "evals" / f"{name}{suffix}"
                    jobs.append(Job(f"eval_{name}{suffix}", "evaluate",
                                    dict(policy=str(run), scenario_path=budget.test_scenario, laps=budget.eval_laps,
                                         seed=seed, actions=actions, out_dir=str(ev)),
                                    ev, needs=f"train_{name}"))
    return jobs


def run_train_job(*, scenario: str, algo: str, variant: str, seed: int, epochs: int, steps_per_epoch: int,
                  out: str) -> None:
    """One training of the grid (in its child process): a new run, or the resumed one."""
    from tprl_sumo import scenario as scenario_mod
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.training import train

    cfg = TrainConfig().with_overrides({
        "env.scenario": str(scenario_mod.resolve_path(scenario).resolve()), "run.algo": algo,
        "env.variant": variant, "run.seed": seed, "run.epochs": epochs, "run.steps_per_epoch": steps_per_epoch,
        "run.progress": False})
    run = Path(out)
    train(cfg, run, resume=run.exists() and any(run.iterdir()))


def run_evaluate_job(**kwargs: Any) -> None:
    """One evaluation of the grid (in its child process), without a progress bar."""
    from tprl_sumo.evaluation.evaluate import evaluate

    evaluate(**kwargs, progress=False)


_RUNNERS = {"train": run_train_job, "evaluate": run_evaluate_job}


def _run_job(job: Job, logs: Path) -> tuple[str, int, float]:
    if job.kind == "evaluate" and job.out.exists():
        shutil.rmtree(job.out)  # an evaluation cut short leaves nothing worth keeping (it writes atomically)
    rc, dt = run_logged(_RUNNERS[job.kind], logs / f"{job.name}.log", **job.kwargs)
    return job.name, rc, dt


def reproduce(budget_name: str, out_dir: str | Path, workers: int | None = None, progress: bool = True,
              algos=ALGOS, variants=VARIANTS, train_scenario: str | Path | None = None,
              epochs: int | None = None, ray_address: str | None = None,
              cpus_per_job: float = 1.0) -> dict[str, Any]:
    """Run (or continue) a reproduction; returns the job summary and the report's files.

    `algos` / `variants` select a part of the comparison; `train_scenario` (e.g. the progress-reward oval) and
    `epochs` override the budget's. A resumed directory must be asked for with the same selection. With
    `ray_address` every job is a Ray task of `cpus_per_job` CPUs (evaluations after their training). A job
    that fails is retried once; then it is reported by name with its log, and the others go on.
    """
    if not cpus_per_job > 0:
        raise UserError(f"--cpus-per-job: must be > 0 (got {cpus_per_job})")
    if budget_name not in BUDGETS:
        raise UserError(f"--budget: must be one of {', '.join(BUDGETS)} (got {budget_name!r})")
    bad = [a for a in algos if a not in ALGOS] + [v for v in variants if v not in VARIANTS]
    if bad or not algos or not variants:
        raise UserError(f"--algos / --variants: expected a non-empty choice of {', '.join(ALGOS)} and "
                        f"{', '.join(VARIANTS)} (got {', '.join(bad) or 'nothing'})")
    budget = BUDGETS[budget_name]
    if epochs is not None:
        if epochs < 1:
            raise UserError(f"--epochs: must be >= 1 (got {epochs})")
        budget = replace(budget, epochs=int(epochs))
    if train_scenario is not None:
        from tprl_sumo import scenario as scenario_mod

        scenario_mod.load(train_scenario)  # a broken file fails here (exit 2), not in every training job
        budget = replace(budget, train_scenario=str(train_scenario))
    out = Path(out_dir)
    marker = out / "reproduce.json"
    spec = {"budget": budget_name, "spec": budget.__dict__ | {"seeds": list(budget.seeds)},
            "algos": list(algos), "variants": list(variants)}
    if out.exists() and any(out.iterdir()) and not marker.is_file():
        raise UserError(f"--out {out}: directory exists, is not empty and is not a reproduction; choose another")
    if marker.is_file():
        prev = json.loads(marker.read_text())
        prev.setdefault("algos", list(ALGOS))
        prev.setdefault("variants", list(VARIANTS))
        if prev != spec:
            diff = [k for k in ("budget", "algos", "variants") if prev.get(k) != spec[k]] + [
                k for k in spec["spec"] if prev.get("spec", {}).get(k) != spec["spec"][k]]
            was = ", ".join(f"{k}={prev.get(k, prev.get('spec', {}).get(k))!r}" for k in diff)
            raise UserError(f"--out {out}: holds a reproduction with other settings ({', '.join(diff)}; it has "
                            f"{was}); resume it with the same options or choose another directory")
    if ray_address is not None:
        from tprl_sumo.agents.rollout_workers import check_ray_address

        check_ray_address(ray_address)  # a cluster that is not there leaves DIR as it was
    (out / "logs").mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(spec, indent=1))
    jobs = plan_jobs(budget, out, algos, variants)
    todo = [j for j in jobs if not j.done(budget)]
    finished = {j.name for j in jobs if j not in todo}
    failed: dict[str, int] = {}
    retried: set[str] = set()
    times: dict[str, float] = {}
    t_start = time.perf_counter()
    ex = JobExecutor(workers or 0, ray_address, cpus_per_job)
    try:
        with tqdm(total=len(jobs), initial=len(finished), unit="job", disable=not progress) as bar:
            running: dict[Future, Job] = {}
            pending = list(todo)
            while pending or running:
                ready = [j for j in pending if j.needs is None or j.needs in finished]
                blocked = [j for j in pending if j.needs in failed]
                for j in blocked:
                    pending.remove(j)
                    failed[j.name] = -1
                    bar.update(1)
                while ready and len(running) < ex.slots:
                    j = ready.pop(0)
                    pending.remove(j)
                    running[ex.submit(_run_job, j, out / "logs")] = j
                if not running:
                    break
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    job = running.pop(fut)
                    # a Ray task lost with its node: like a failed job
                    name, rc, dt = result_or_lost(fut, out / "logs" / f"{job.name}.log", (job.name, 1, 0.0))
                    times[name] = round(times.get(name, 0.0) + dt, 1)
                    if rc == 0:
                        finished.add(name)
                        bar.update(1)
                    elif name not in retried:  # once more: a killed node or a transient failure
                        retried.add(name)
                        pending.insert(0, job)
                    else:
                        failed[name] = rc
                        bar.update(1)
                    bar.set_postfix_str(f"{name}: {'ok' if rc == 0 else f'exit {rc}'}")
    finally:
        ex.close()
    wall = time.perf_counter() - t_start
    summary: dict[str, Any] = {"budget": budget_name, "jobs": len(jobs), "finished": len(finished),
                               "failed": failed, "retried": sorted(retried), "wall_s": round(wall, 1),
                               "job_s": times, "ray": ray_address}
    if (out / "evals").is_dir():
        from tprl_sumo.evaluation.report import report

        dirs = [str(out / "runs")] if (out / "runs").is_dir() else []
        summary["report"] = report(dirs + [str(out / "evals")], out / "report")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if failed:
        logs = ", ".join(f"{n} ({out / 'logs' / (n + '.log')})" for n in sorted(failed))
        raise UserError(f"{len(failed)} job(s) failed after a retry: {logs}; run the same command again to retry "
                        "them")
    return summary
