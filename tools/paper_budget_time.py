"""How long a whole `tprl reproduce` grid takes on N cores, from the job times a reproduction measured.

    python tools/paper_budget_time.py /work/repro_paper [--cores 1 2 8 32] [--epoch-s ddqn:tprl=5.1 ...] [--json]

Reads DIR/reproduce.json (budget, algos, variants), DIR/summary.json (`job_s`: each job's wall time [s]) and
DIR/runs/*/metrics.csv (`time_epoch_s`). The grid is `reproduce.plan_jobs` for the budget with every algo and
variant (what `tprl reproduce --budget B` runs by default), and its wall time on N cores is the reproduction's
own scheduler replayed with those durations: jobs in plan order, an evaluation once its training is done, at
most N jobs at once (`--workers N`, or Ray with N CPUs and `--cpus-per-job 1`), each job one process on one
core. Two sets of durations:

- measured: each training and evaluation the wall time DIR measured (on its machine, at its load);
- quiet: a training = epochs x its median epoch time (robust to the stretches where the machine was shared;
  the evaluations as measured).

A training or evaluation DIR did not run is estimated, and marked so. A training: `--epoch-s ALGO:VARIANT=S`
(per-epoch seconds, e.g. from `tprl bench train`; given, it overrides DIR's measurement) x epochs; or `--like
ALGO:VARIANT=ALGO2:VARIANT2*F` (DIR's ALGO2 VARIANT2 times x F, the ratio of the two measured side by side);
else the training of the variant with the same per-step cost (tprl-mean from tprl, period-skip from no-skip)
and the same algo. An evaluation: the mean measured evaluation of that variant (or its look-alike, else of
all), across algos.
"""

from __future__ import annotations

import argparse
import csv
import heapq
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from tprl_sumo.agents.config import ALGOS
from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.evaluation.reproduce import BUDGETS, Job, plan_jobs

#: a variant not run borrows the measurements of the one with the same cost per simulation step
LOOKALIKE = {"tprl-mean": "tprl", "tprl": "tprl-mean", "period-skip": "no-skip", "no-skip": "period-skip"}


class Missing(ValueError):
    """DIR lacks what the estimate needs (the message names the file and field)."""


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise Missing(f"{path}: not found (is this a `tprl reproduce` directory?)") from None
    except json.JSONDecodeError as exc:
        raise Missing(f"{path}: not JSON ({exc})") from None


def _median_epoch_s(metrics: Path) -> float:
    with metrics.open() as fh:
        rows = [float(r["time_epoch_s"]) for r in csv.DictReader(fh) if r.get("time_epoch_s")]
    if not rows:
        raise Missing(f"{metrics}: no time_epoch_s column values")
    return statistics.median(rows)


def _key(job: Job) -> tuple[str, str, str]:
    """(kind, algo, variant) of a policy job, or (kind, name, '') of a reference."""
    if job.kind == "train":
        return "train", job.kwargs["algo"], job.kwargs["variant"]
    name = job.name.removeprefix("eval_")
    for algo in ALGOS:
        for variant in VARIANTS:
            if name.startswith(f"{algo}_{variant}_s"):
                return "evaluate", algo, variant
    return "reference", name, ""


Like = dict[tuple[str, str], tuple[tuple[str, str], float]]


def _train_time(per_epoch: dict, median_epoch: dict, epoch_s: dict[tuple[str, str], float], like: Like, a: str,
                v: str, seed: int, src: Path, alike_ok: bool = True) -> tuple[float, float, str]:
    """Per-epoch seconds (measured, quiet) of an `a` training of `v` and where they came from: measured in DIR,
    --epoch-s, --like (another training's x a factor), or the look-alike variant's (once, no chains)."""
    if (a, v) in epoch_s:  # given: it overrides DIR's (e.g. idle-machine bench epochs for every training)
        return epoch_s[(a, v)], epoch_s[(a, v)], "--epoch-s"
    if (a, v) in per_epoch:
        pe, me = per_epoch[(a, v)], median_epoch[(a, v)]
        if seed in pe:
            return pe[seed], me[seed], "measured"
        return statistics.mean(pe.values()), statistics.mean(me.values()), f"mean training of {a} {v}"
    if (a, v) in like:
        (a2, v2), factor = like[(a, v)]
        m, q, how = _train_time(per_epoch, median_epoch, epoch_s, {}, a2, v2, seed, src)
        return m * factor, q * factor, f"{a2} {v2} ({how}) x {factor:g}"
    if alike_ok:
        try:
            m, q, how = _train_time(per_epoch, median_epoch, epoch_s, like, a, LOOKALIKE[v], seed, src, False)
        except Missing:
            pass
        else:
            return m, q, f"as {a} {LOOKALIKE[v]}: {how}"
    raise Missing(f"{src}: no measured {a} training of {v!r} or {LOOKALIKE[v]!r}; give --epoch-s {a}:{v}=SECONDS "
                  f"or --like {a}:{v}=ALGO:VARIANT*FACTOR")


def durations(src: Path, budget_name: str, epoch_s: dict[tuple[str, str], float],
              like: Like | None = None, algos: tuple[str, ...] = ALGOS,
              variants: tuple[str, ...] = VARIANTS) -> dict[str, Any]:
    """Each job of the full grid of `budget_name`: its duration [s] measured and quiet, and where it came from.
    Trainings scale with the epochs, evaluations with the laps, when DIR's budget had other numbers."""
    spec = _read_json(src / "reproduce.json")
    job_s: dict[str, float] = _read_json(src / "summary.json").get("job_s") or {}
    if not job_s:
        raise Missing(f"{src / 'summary.json'}: no job_s (per-job wall times); run `tprl reproduce` to the end")
    there = BUDGETS[spec["budget"]]
    epochs_there = int(spec.get("spec", {}).get("epochs", there.epochs))
    laps_there = int(spec.get("spec", {}).get("eval_laps", there.eval_laps))
    budget = BUDGETS[budget_name]
    like = like or {}
    laps = budget.eval_laps / laps_there
    per_epoch: dict[tuple[str, str], dict[int, float]] = {}  # (algo, variant) -> seed -> job wall / epochs
    median_epoch: dict[tuple[str, str], dict[int, float]] = {}  # ... -> seed -> median time_epoch_s
    evals: dict[str, list[float]] = {}  # variant -> its measured evaluation times
    for job in plan_jobs(there, src, spec["algos"], spec["variants"]):
        if job.name not in job_s:
            raise Missing(f"{src / 'summary.json'}: job_s has no {job.name!r} (a job run in an earlier session?)")
        kind, a, v = _key(job)
        if kind == "train":
            seed = int(job.kwargs["seed"])
            per_epoch.setdefault((a, v), {})[seed] = job_s[job.name] / epochs_there
            median_epoch.setdefault((a, v), {})[seed] = _median_epoch_s(Path(job.out) / "metrics.csv")
        elif kind == "evaluate":
            evals.setdefault(v, []).append(job_s[job.name])

    out: dict[str, Any] = {}
    for job in plan_jobs(budget, src, algos, variants):  # in the scheduler's order
        kind, a, v = _key(job)
        if kind == "reference":
            if job.name not in job_s:
                raise Missing(f"{src / 'summary.json'}: job_s has no {job.name!r}")
            t = job_s[job.name] * laps
            out[job.name] = {"job": job, "measured": t, "quiet": t, "source": "measured"}
        elif kind == "evaluate":
            if (a, v) in per_epoch and job.name in job_s:
                t, how = job_s[job.name], "measured"
            elif evals.get(v) or evals.get(LOOKALIKE[v]):
                w = v if evals.get(v) else LOOKALIKE[v]
                t, how = statistics.mean(evals[w]), f"mean evaluation of {w}"
            else:  # DIR did not evaluate this pair of variants: its evaluations of the others
                t, how = statistics.mean(t for ts in evals.values() for t in ts), "mean evaluation of every variant"
            out[job.name] = {"job": job, "measured": t * laps, "quiet": t * laps, "source": how}
        else:
            m, q, how = _train_time(per_epoch, median_epoch, epoch_s, like, a, v, int(job.kwargs["seed"]), src)
            out[job.name] = {"job": job, "measured": m * budget.epochs, "quiet": q * budget.epochs, "source": how}
    return out


def makespan(jobs: list[tuple[str, str | None, float]], cores: int) -> float:
    """Wall time [s] of `reproduce`'s scheduler on `cores` slots: (name, needs, seconds) in plan order; a free
    slot takes the first job whose training is done."""
    pending = list(jobs)
    finished: set[str] = set()
    running: list[tuple[float, str]] = []  # (end time, name)
    now = 0.0
    while pending or running:
        ready = [j for j in pending if j[1] is None or j[1] in finished]
        while ready and len(running) < cores:
            j = ready.pop(0)
            pending.remove(j)
            heapq.heappush(running, (now + j[2], j[0]))
        now, name = heapq.heappop(running)
        finished.add(name)
    return now


def estimate(src: Path, budget_name: str, cores: list[int], epoch_s: dict[tuple[str, str], float],
             like: Like | None = None, algos: tuple[str, ...] = ALGOS,
             variants: tuple[str, ...] = VARIANTS) -> dict[str, Any]:
    """The grid's wall time on each of `cores`, measured and quiet, with its lower bounds and job sources."""
    d = durations(src, budget_name, epoch_s, like, algos, variants)
    rows = []
    for n in cores:
        row: dict[str, Any] = {"cores": n}
        for which in ("measured", "quiet"):
            jobs = [(name, x["job"].needs, x[which]) for name, x in d.items()]
            total = sum(t for *_, t in jobs)
            longest = max(x[which] + max((y[which] for y in d.values() if y["job"].needs == name), default=0.0)
                          for name, x in d.items())
            row[which] = {"wall_h": makespan(jobs, n) / 3600, "work_over_cores_h": total / n / 3600,
                          "critical_path_h": longest / 3600}
        rows.append(row)
    sources: dict[str, int] = {}
    for x in d.values():
        sources[x["source"]] = sources.get(x["source"], 0) + 1
    return {"dir": str(src), "budget": budget_name, "jobs": len(d),
            "trainings": sum(1 for x in d.values() if x["job"].kind == "train"),
            "total_job_h": {w: sum(x[w] for x in d.values()) / 3600 for w in ("measured", "quiet")},
            "sources": sources, "rows": rows,
            "jobs_s": {name: {"measured": round(x["measured"], 1), "quiet": round(x["quiet"], 1),
                              "source": x["source"]} for name, x in d.items()}}


def _epoch_arg(text: str) -> tuple[tuple[str, str], float]:
    try:
        key, value = text.split("=")
        algo, variant = key.split(":")
        seconds = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ALGO:VARIANT=SECONDS, got {text!r}") from None
    if algo not in ALGOS or variant not in VARIANTS or not seconds > 0:
        raise argparse.ArgumentTypeError(f"expected ALGO in {ALGOS}, VARIANT in {VARIANTS} and SECONDS > 0, got "
                                         f"{text!r}")
    return (algo, variant), seconds


def _like_arg(text: str) -> tuple[tuple[str, str], tuple[tuple[str, str], float]]:
    try:
        key, value = text.split("=")
        algo, variant = key.split(":")
        ref, factor = value.split("*")
        algo2, variant2 = ref.split(":")
        f = float(factor)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ALGO:VARIANT=ALGO:VARIANT*FACTOR, got {text!r}") from None
    if {algo, algo2} - set(ALGOS) or {variant, variant2} - set(VARIANTS) or not f > 0:
        raise argparse.ArgumentTypeError(f"expected algos in {ALGOS}, variants in {VARIANTS} and FACTOR > 0, got "
                                         f"{text!r}")
    return (algo, variant), ((algo2, variant2), f)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path, help="a `tprl reproduce` output directory run to the end")
    p.add_argument("--budget", default="paper", choices=list(BUDGETS), help="the grid to estimate (default paper)")
    p.add_argument("--cores", type=int, nargs="+", default=[1, 2, 8, 32])
    p.add_argument("--epoch-s", type=_epoch_arg, nargs="*", default=[], dest="epoch_s",
                   help="per-epoch seconds of a training DIR did not run, ALGO:VARIANT=S")
    p.add_argument("--like", type=_like_arg, nargs="*", default=[],
                   help="a training DIR did not run as another's times x a factor (measured side by side, e.g. "
                        "with `tprl train --epochs 2`): ALGO:VARIANT=ALGO:VARIANT*FACTOR")
    p.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS), help="a part of the grid only")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS), help="a part of the grid only")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.cores):
        p.error(f"--cores: each must be >= 1 (got {args.cores})")
    try:
        res = estimate(args.dir, args.budget, args.cores, dict(args.epoch_s), dict(args.like), tuple(args.algos),
                       tuple(args.variants))
    except Missing as exc:
        print(f"paper_budget_time: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{res['budget']} grid from {res['dir']}: {res['jobs']} jobs ({res['trainings']} trainings); job time "
          f"{res['total_job_h']['measured']:.1f} h measured, {res['total_job_h']['quiet']:.1f} h quiet")
    print("sources: " + "; ".join(f"{k}: {v}" for k, v in sorted(res["sources"].items())))
    print("cores | wall [h] measured (work/cores, critical path) | wall [h] quiet (work/cores, critical path)")
    for r in res["rows"]:
        m, q = r["measured"], r["quiet"]
        print(f"{r['cores']:>5} | {m['wall_h']:6.2f} ({m['work_over_cores_h']:.2f}, {m['critical_path_h']:.2f}) "
              f"| {q['wall_h']:6.2f} ({q['work_over_cores_h']:.2f}, {q['critical_path_h']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
