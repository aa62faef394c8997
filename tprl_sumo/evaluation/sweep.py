"""`tprl sweep`: a hyperparameter search over training runs, on Optuna with its SQLite storage.

A trial is one `tprl train` run (`agents.training.train`) in its own child process (one SUMO per process), in
`DIR/trials/<n>/` as a normal run directory. The driver (this process) owns the study's life cycle: it asks
Optuna for each trial's parameters (TPE, seeded per proposal from (--seed, k), so a resumed sweep proposes
what an uninterrupted one would), starts the trial, and tells Optuna its outcome from the
`trial.json` the child wrote. The child reports each epoch's running objective to the same storage and asks the
pruner (a MedianPruner) whether to stop; a pruned trial ends its training cleanly after that epoch (the
`on_epoch` hook of the training loop: checkpoint, metrics and policy written, the run dir intact).

Objectives (maximised unless --direction minimize):
- `train`: the mean of a metrics.csv column (`--metric`, default `step_reward_per_ksim`) over the trial's last
  K epochs (`--last`, default 3; all epochs if there are fewer); epochs where it is empty do not count.
- `eval`: after training, one greedy evaluation of the final policy on a test scenario (`evaluate`), scored by
  `eval_score` (below); pruning still uses the training metric.

Resumable: re-running the same command continues (a study made with other settings is refused, exit 2, naming
the fields). Trials finished before a kill are kept; a trial that was running is marked failed
(`outcome = interrupted`) and its parameters are queued again, so it is retrained as a new trial. Only one
sweep runs on a directory at a time (`sweep.lock`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import multiprocessing
import time
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import tomli_w
from tqdm import tqdm

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.metrics_log import METRIC_COLUMNS, PLACEMENT_COLUMNS
from tprl_sumo.atomic import atomic_write_text
from tprl_sumo.errors import UserError
from tprl_sumo.evaluation.executor import JobExecutor, result_or_lost, run_logged
from tprl_sumo.evaluation.sweep_space import EXECUTION_KEYS, Param, default_space
from tprl_sumo.layout import EpisodeDir, StudyDir, read_csv_rows, read_json
from tprl_sumo.scenario import TEST_SCENARIO

if TYPE_CHECKING:
    import optuna

__all__ = ["SweepError", "eval_score", "sweep", "run_trial", "metric_columns", "running_objective", "STUDY_NAME",
           "OBJECTIVES", "EVAL_SCORE", "DEFAULT_METRIC"]

STUDY_NAME = "tprl-sweep"
OBJECTIVES = ("train", "eval")
DIRECTIONS = ("maximize", "minimize")
PRUNERS = ("median", "none")
DEFAULT_METRIC = "step_reward_per_ksim"
EVAL_ACTIONS = ("greedy", "sample")  # `agents.policy.ACTIONS`, without loading torch in the driver

#: the `--objective eval` score's constants (see `eval_score`)
EVAL_SCORE = {"compliance_floor": 0.95, "compliance_weight": 5.0, "collision_penalty": 2.0,
              "off_road_penalty": 2.0, "brake_weight": 0.1}

#: SQLite is shared by the driver and W trial processes: wait for a lock this long [s], then retry a few times
SQLITE_TIMEOUT_S = 60.0
_RETRIES = 4


class SweepError(RuntimeError):
    """Trials failed twice with the same parameters (a bug or a broken setup, not a bad hyperparameter)."""


# -------------------------------------------------------------------------------------------- objectives
def metric_columns(rule_names: list[str]) -> list[str]:
    """The numeric metrics.csv columns of a run on a scenario with these rules."""
    cols = [c for c in METRIC_COLUMNS if c not in PLACEMENT_COLUMNS and c != "epoch"]
    return cols + [f"{p}_{r}" for p in ("ep", "ksim") for r in rule_names]


def running_objective(rows: list[dict[str, str]], metric: str, last: int) -> float:
    """Mean of `metric` over the last `last` rows where it is defined (NaN if none is)."""
    values = [float(r[metric]) for r in rows[-last:] if r.get(metric) not in (None, "")]
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values)) if values else math.nan


def eval_score(metrics: dict[str, Any], reference_time_cost_s: float) -> tuple[float, dict[str, float]]:
    """The `--objective eval` score of an evaluation's metrics.json (higher is better) and its terms:

        score = - time_cost_s / reference_time_cost_s                       (the rule baseline's: -1)
                - 5 * sum over rules of max(0, 0.95 - rule_compliance)       (each rule's shortfall under 95 %)
                - 2 * collisions - 2 * [off_road_steps > 0]                   (safety failures)
                - 0.1 * emergency_brake_rate                                  (brakes per lap)

    So one percentage point of compliance below 95 % weighs as much as 5 % more travel time than the rule-based
    reference, and one collision as much as twice its travel time."""
    c = EVAL_SCORE
    shortfall = sum(max(0.0, c["compliance_floor"] - float(v)) for v in metrics["rule_compliance"].values())
    terms = {
        "time": -float(metrics["time_cost_s"]) / reference_time_cost_s,
        "compliance": -c["compliance_weight"] * shortfall,
        "collisions": -c["collision_penalty"] * float(metrics["collisions"]),
        "off_road": -c["off_road_penalty"] * float(metrics["off_road_steps"] > 0),
        "emergency_brakes": -c["brake_weight"] * float(metrics["emergency_brake_rate"]),
    }
    return sum(terms.values()), terms


# -------------------------------------------------------------------------------------------- storage
def _storage(url: str, timeout_s: float = SQLITE_TIMEOUT_S) -> optuna.storages.RDBStorage:
    """The study's storage; a connection waits up to `timeout_s` [s] for another's lock."""
    import optuna

    return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": timeout_s}})


def _make_pruner(spec: dict[str, Any]) -> optuna.pruners.BasePruner:
    import optuna

    if spec["kind"] == "none":
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(n_startup_trials=spec["startup_trials"],
                                       n_warmup_steps=spec["warmup_epochs"], interval_steps=1)


def _locked_db(exc: BaseException | None) -> bool:
    """Whether `exc` (or what caused it: Optuna wraps SQLAlchemy's errors) is SQLite's 'database is locked'."""
    while exc is not None:
        if "database is locked" in str(exc):
            return True
        exc = exc.__cause__
    return False


def _retrying(fn: Callable[..., Any], *args: Any) -> Any:
    """`fn(*args)`, tried again (after 1, 2, 4 s) when SQLite stays locked past its timeout (W trial processes
    and the driver write to one file)."""
    from optuna.exceptions import StorageInternalError
    from sqlalchemy.exc import OperationalError

    for attempt in range(_RETRIES):
        try:
            return fn(*args)
        except (OperationalError, StorageInternalError) as exc:
            if not _locked_db(exc) or attempt == _RETRIES - 1:
                raise
            time.sleep(1.0 * 2**attempt)
    raise AssertionError("unreachable")


def _trial_id(storage: optuna.storages.BaseStorage, number: int) -> int:
    return storage.get_trial_id_from_study_id_trial_number(storage.get_study_id_from_name(STUDY_NAME), number)


# -------------------------------------------------------------------------------------------- one trial
def run_trial(*, study_dir: str, number: int, config: dict[str, Any], metric: str, last: int,
              pruner: dict[str, Any], evaluation: dict[str, Any] | None) -> None:
    """Trial `number` in its child process: train `config` into DIR/trials/<number>/, report each epoch's running
    objective to the study and stop when pruned; then (objective eval) evaluate the policy. Writes trial.json."""
    import optuna

    from tprl_sumo.agents.training import train

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    d = StudyDir(Path(study_dir))
    run = d.trial(number)
    storage = _storage(d.url)
    study = optuna.load_study(study_name=STUDY_NAME, storage=storage, pruner=_make_pruner(pruner),
                              sampler=optuna.samplers.RandomSampler())  # this process never samples
    tid = _trial_id(storage, number)
    trial = optuna.trial.Trial(study, tid)
    parent = multiprocessing.parent_process()
    seen: dict[str, Any] = {"pruned_at": None, "abandoned": None, "reported": {}}

    def on_epoch(row: dict[str, Any]) -> bool:
        epoch = int(row["epoch"])
        if parent is not None and not parent.is_alive():
            seen["abandoned"] = "the sweep process is gone"
        elif _retrying(storage.get_trial, tid).state != optuna.trial.TrialState.RUNNING:
            seen["abandoned"] = "the study no longer has this trial running (the sweep was interrupted)"
        if seen["abandoned"]:
            return True
        value = running_objective(read_csv_rows(run.metrics), metric, last)
        if math.isnan(value):
            return False  # nothing to compare yet (e.g. no episode finished): neither report nor prune
        _retrying(trial.report, value, epoch)
        seen["reported"][epoch] = value
        if _retrying(trial.should_prune):
            seen["pruned_at"] = epoch
            return True
        return False

    summary = train(TrainConfig.from_dict(config, source=f"trial {number}"), run.root, on_epoch=on_epoch)
    out: dict[str, Any] = {"number": number, "epochs": summary["epochs"], "reported": seen["reported"]}
    if seen["abandoned"]:
        out |= {"state": "abandoned", "reason": seen["abandoned"]}
    elif seen["pruned_at"] is not None:
        out |= {"state": "pruned", "epoch": seen["pruned_at"]}
    else:
        value = running_objective(read_csv_rows(run.metrics), metric, last)
        out |= {"state": "undefined" if math.isnan(value) else "complete", "train_value": value}
        if evaluation is not None and out["state"] == "complete":
            from tprl_sumo.evaluation.evaluate import evaluate

            ev = d.evaluation(number)
            metrics = evaluate(str(run.root), evaluation["scenario"], ev.root, laps=evaluation["laps"],
                               seed=evaluation["seed"], progress=False, actions=evaluation["actions"])
            score, terms = eval_score(metrics, evaluation["reference_time_cost_s"])
            out |= {"eval": str(ev.root), "eval_terms": terms}
            value = score
        out["value"] = None if math.isnan(value) else value
    atomic_write_text(d.outcome(number), json.dumps(out, indent=1))


def _trial_job(study_dir: str, number: int, kwargs: dict[str, Any]) -> int:
    """One trial as an executor job (a local thread or a Ray task): `run_trial` in a child; its exit status."""
    d = StudyDir(Path(study_dir))
    rc, _ = run_logged(run_trial, d.log(f"trial_{number}"), study_dir=study_dir, number=number, **kwargs)
    return rc


def _reference_job(policy: str, scenario_path: str, out_dir: str, laps: int, seed: int) -> None:
    from tprl_sumo.evaluation.evaluate import evaluate

    evaluate(policy, scenario_path, out_dir, laps=laps, seed=seed, progress=False)


# -------------------------------------------------------------------------------------------- the driver
@contextlib.contextmanager
def _locked(d: StudyDir) -> Iterator[None]:
    """Hold DIR/sweep.lock (one sweep per study directory; a second one is refused)."""
    fh = open(d.lock, "a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"--study {d.root}: another tprl sweep is running on it (it holds {d.lock})") from None
        yield
    finally:
        fh.close()


def _compare(d: StudyDir, spec: dict[str, Any]) -> bool:
    """Whether DIR already holds this sweep (True), is new (False); refuses another sweep or foreign files."""
    root = d.root
    if root.exists() and not root.is_dir():
        raise UserError(f"--study {root}: exists and is not a directory")
    if not d.marker.is_file():
        if root.is_dir() and any(p != d.lock for p in root.iterdir()):  # a lock alone: killed before its marker
            raise UserError(f"--study {root}: directory exists, is not empty and is not a tprl sweep; choose another")
        return False
    try:
        prev = read_json(d.marker)
    except (OSError, ValueError) as exc:
        raise UserError(f"--study {root}: cannot read {d.marker.name} ({exc}); not a usable sweep directory") from None
    if prev == spec:
        return True
    diff = []
    for k in spec:
        if k in ("base_config", "space"):
            a, b = prev.get(k) or {}, spec[k]
            what = "search space" if k == "space" else "fixed config (--config / --set)"
            diff += [f"{what} {kk}: it has {a.get(kk, 'nothing')!r}, asked {b.get(kk, 'nothing')!r}"
                     for kk in sorted(set(a) | set(b)) if a.get(kk) != b.get(kk)]
        elif prev.get(k) != spec[k]:
            diff.append(f"{k}: it has {prev.get(k)!r}, asked {spec[k]!r}")
    raise UserError(f"--study {root}: holds a sweep with other settings ({'; '.join(diff) or 'format'}); resume it "
                    "with the same options or choose another directory")


#: the user attributes of a trial that re-runs another's parameters (after an interruption, or once after a failure)
_REQUEUE_ATTRS = {"requeued_from", "retry_of", "unproposed"}  # trials that are not a fresh proposal


def _counted(t: optuna.trial.FrozenTrial) -> bool:
    """A trial that ran to an outcome: complete, pruned, or with an undefined objective."""
    from optuna.trial import TrialState

    return t.state in (TrialState.COMPLETE, TrialState.PRUNED) or (
        t.state == TrialState.FAIL and t.user_attrs.get("outcome") == "undefined")


class _Study:
    """The driver's side of the study: asking, telling, re-queuing (one process: the driver holds the lock)."""

    def __init__(self, d: StudyDir, spec: dict[str, Any], space: dict[str, Param], base: TrainConfig) -> None:
        import optuna

        self.d, self.spec, self.space, self.base = d, spec, space, base
        self.storage = _storage(d.url)
        self.study = optuna.create_study(storage=self.storage, study_name=STUDY_NAME, load_if_exists=True,
                                         direction=spec["direction"], pruner=_make_pruner(spec["pruner"]))
        self.dists = {k: p.distribution() for k, p in space.items()}
        self.errors: list[int] = []

    def trials(self, *states: Any) -> list[optuna.trial.FrozenTrial]:
        return self.study.get_trials(deepcopy=False, states=states or None)

    def counted(self) -> int:
        return sum(_counted(t) for t in self.trials())

    def config(self, params: dict[str, Any]) -> TrainConfig:
        """`base` with a trial's parameters (Optuna's values decoded)."""
        return self.base.with_overrides({k: self.space[k].value(v) for k, v in params.items()},
                                        source="trial parameters")

    def ask(self) -> optuna.trial.Trial:
        """The next trial: a queued one first, else TPE's proposal, its sampler seeded from (--seed, k) for the k-th
        proposal (re-queued trials do not count), so that each proposal depends only on the seed and the history
        of complete trials: a sweep resumed after a kill proposes what an uninterrupted one would."""
        import optuna

        k = sum(not (_REQUEUE_ATTRS & set(t.user_attrs)) for t in self.trials())
        seed = int(np.random.SeedSequence([self.spec["seed"], k, 0x5EED]).generate_state(1)[0])
        self.study.sampler = optuna.samplers.TPESampler(seed=seed)
        trial = _retrying(self.study.ask, self.dists)
        trial.set_user_attr("dir", str(self.d.trial(trial.number).root))
        return trial

    def _set(self, number: int, **attrs: Any) -> None:
        tid = _trial_id(self.storage, number)
        for k, v in attrs.items():
            _retrying(self.storage.set_trial_user_attr, tid, k, v)

    def conclude(self, t: optuna.trial.FrozenTrial | optuna.trial.Trial, rc: int | None) -> str:
        """Tell Optuna how trial `t` ended, from its trial.json; re-queue an interrupted or failed one."""
        from optuna.trial import TrialState

        number = t.number
        path = self.d.outcome(number)
        res = read_json(path) if path.is_file() else {}
        state = res.get("state")
        log = str(self.d.log(f"trial_{number}"))
        if state == "complete":
            if "eval_terms" in res:
                self._set(number, eval=res["eval"], eval_terms=res["eval_terms"], train_value=res["train_value"])
            self._set(number, outcome="complete", epochs=res["epochs"])
            _retrying(self.study.tell, number, res["value"])
        elif state == "pruned":
            self._set(number, outcome="pruned", epochs=res["epochs"])
            _retrying(self.study.tell, number, None, TrialState.PRUNED)
        elif state == "undefined":
            self._set(number, outcome="undefined", epochs=res["epochs"],
                      reason=f"{self.spec['metric']} is empty in every one of the last epochs")
            _retrying(self.study.tell, number, None, TrialState.FAIL)
        elif rc is None and set(t.params) != set(self.dists):
            # killed while Optuna wrote its parameters: it never ran. A fresh proposal was never whole: it is not
            # re-queued and does not count as one (the next ask proposes what it would have). A queued trial
            # (re-queued or a retry) keeps its queued parameters: queued again with its attributes.
            frozen = _retrying(self.storage.get_trial, _trial_id(self.storage, number))
            fixed: dict[str, Any] | None = frozen.system_attrs.get("fixed_params")
            queued = fixed is not None and bool(_REQUEUE_ATTRS & set(t.user_attrs))
            self._set(number, outcome="interrupted", unproposed=not queued,
                      reason="the sweep stopped while this trial's parameters were being drawn; it never ran")
            _retrying(self.study.tell, number, None, TrialState.FAIL)
            if queued:
                attrs = {k: t.user_attrs[k] for k in ("requeued_from", "retry_of") if k in t.user_attrs}
                _retrying(self.study.enqueue_trial, dict(fixed or {}), attrs)
            state = "interrupted"
        elif rc is None or rc == 130 or state == "abandoned":
            self._requeue(t, "interrupted", "the sweep stopped while it ran")
            state = "interrupted"
        else:
            retry = "retry_of" not in t.user_attrs
            self._requeue(t, "error", f"exit status {rc}; see {log}", again=retry)
            if not retry:
                self.errors.append(number)
            state = "error"
        return state

    def _requeue(self, t: Any, outcome: str, reason: str, again: bool = True) -> None:
        from optuna.trial import TrialState

        self._set(t.number, outcome=outcome, reason=reason)
        _retrying(self.study.tell, t.number, None, TrialState.FAIL)
        if again:
            key = "requeued_from" if outcome == "interrupted" else "retry_of"
            attrs = {key: t.number} | ({"retry_of": t.user_attrs["retry_of"]} if "retry_of" in t.user_attrs else {})
            _retrying(self.study.enqueue_trial, dict(t.params), attrs)

    def recover(self) -> dict[int, str]:
        """Trials left RUNNING by a killed sweep: concluded from their trial.json if they finished, else failed as
        interrupted and queued again (no other sweep can be running them: the driver holds the lock)."""
        from optuna.trial import TrialState

        return {t.number: self.conclude(t, None) for t in self.trials(TrialState.RUNNING)}

    def best(self) -> optuna.trial.FrozenTrial | None:
        from optuna.trial import TrialState

        return self.study.best_trial if self.trials(TrialState.COMPLETE) else None


def _write_best(st: _Study) -> dict[str, Any] | None:
    best = st.best()
    if best is None:
        return None
    cfg = st.config(best.params)
    head = (f"# The best trial of the sweep in {st.d.root}: trial {best.number}, {st.spec['objective']} objective "
            f"{best.value!r}.\n# The full resolved TrainConfig; train with it: "
            f"tprl train --config {st.d.best} --out RUN_DIR [--epochs E]\n")
    atomic_write_text(st.d.best, head + tomli_w.dumps(cfg.to_dict()))
    return {"number": best.number, "value": best.value,
            "params": {k: st.space[k].value(v) for k, v in best.params.items()},
            "dir": str(st.d.trial(best.number).root), "config": str(st.d.best)}


def _write_importance(st: _Study) -> dict[str, Any]:
    """Optuna's parameter importances (its default evaluator, PED-ANOVA) over the complete trials."""
    import optuna
    from optuna.trial import TrialState

    n = len(st.trials(TrialState.COMPLETE))
    res: dict[str, Any] = {"evaluator": "PedAnovaImportanceEvaluator (optuna.importance's default)",
                           "complete_trials": n, "importances": {}}
    if n < 2:
        res["note"] = "needs at least 2 complete trials"
    else:
        with warnings.catch_warnings(record=True) as caught:  # Optuna warns of ties: keep it in the note
            warnings.simplefilter("always")
            try:
                res["importances"] = {k: float(v)
                                      for k, v in optuna.importance.get_param_importances(st.study).items()}
            except (ValueError, RuntimeError) as exc:
                res["note"] = f"not computable: {exc}"
        notes = ([f"only {n} complete trials: the importances are rough"] if n < 10 and res["importances"] else [])
        notes += [str(w.message) for w in caught]
        if notes:
            res["note"] = "; ".join(notes)
    atomic_write_text(st.d.importance, json.dumps(res, indent=1))
    return res


def _stop_local_children() -> None:
    """Ctrl-C / SIGTERM of the driver: SIGTERM to its own trial processes (each stops like `tprl train` does)."""
    for child in multiprocessing.active_children():
        child.terminate()


def sweep(base: TrainConfig, study_dir: str | Path, trials: int, *, space: dict[str, Param] | None = None,
          objective: str = "train", metric: str = DEFAULT_METRIC, last: int = 3, direction: str = "maximize",
          eval_scenario: str = TEST_SCENARIO, eval_laps: int = 2, eval_actions: str = "greedy",
          pruner: str = "median", prune_warmup: int | None = None, prune_startup: int = 5,
          workers: int | None = None, ray_address: str | None = None, cpus_per_trial: float = 1.0,
          progress: bool = True) -> dict[str, Any]:
    """Run (or continue) a sweep of `trials` trials (complete, pruned or undefined; re-queued ones do not count)
    of `base` (the resolved TrainConfig: scenario, algo, variant, epochs, steps, seed, every fixed key) over
    `space` (default: `default_space(base)`) into `study_dir`. Returns the closing summary (also summary.json).

    `workers` trials run at once (default: 1 locally, as many as the cluster's CPUs allow on Ray), as local
    processes or (`ray_address`) as Ray tasks of `cpus_per_trial` CPUs.
    Raises `UserError` on bad input before anything is written, `SweepError` when a trial failed twice."""
    _check_args(trials=trials, objective=objective, last=last, direction=direction, eval_laps=eval_laps,
                eval_actions=eval_actions, pruner=pruner, prune_warmup=prune_warmup, prune_startup=prune_startup,
                workers=workers, cpus_per_trial=cpus_per_trial)
    base = base.validate()
    space = space if space is not None else default_space(base)
    rules = [r.name for r in scenario_mod.load(base.env.scenario).rules]
    cols = metric_columns(rules)
    if metric not in cols:
        raise UserError(f"--metric: {metric!r} is not a numeric metrics.csv column of this scenario; expected one "
                        f"of {', '.join(cols)}")
    last = min(last, base.run.epochs)
    evaluation: dict[str, Any] | None = None
    if objective == "eval":
        sc = scenario_mod.load(eval_scenario)  # a broken file fails here (exit 2), before anything is written
        missing = sorted(set(rules) - {r.name for r in sc.rules})
        if missing:
            raise UserError(f"--eval-scenario {eval_scenario}: lacks the training scenario's rules {missing} (a "
                            "trained policy is evaluated on the rules it was trained with)")
        evaluation = {"scenario": str(Path(sc.path).resolve()) if sc.path else str(eval_scenario),
                      "laps": eval_laps, "actions": eval_actions, "seed": base.run.seed}
    covered = {"env.scenario": "scenario", "run.algo": "algo", "env.variant": "variant", "run.epochs": "epochs",
               "run.steps_per_epoch": "steps_per_epoch", "run.seed": "seed"}
    flat = base.flat()
    spec: dict[str, Any] = {
        "format": 1,
        **{name: flat[key] for key, name in covered.items()},
        "objective": objective, "metric": metric, "last": last, "direction": direction,
        "evaluation": evaluation and {k: v for k, v in evaluation.items() if k != "seed"},
        "eval_score": EVAL_SCORE if objective == "eval" else None,
        "pruner": {"kind": pruner, "startup_trials": prune_startup,
                   "warmup_epochs": prune_warmup if prune_warmup is not None else last},
        "sampler": "tpe",
        "space": {k: p.to_dict() for k, p in space.items()},
        "base_config": {k: v for k, v in flat.items()
                        if k not in covered and k not in space and k not in EXECUTION_KEYS},
    }
    d = StudyDir(Path(study_dir))
    resumed = _compare(d, spec)
    if ray_address is not None:
        from tprl_sumo.agents.rollout_workers import check_ray_address

        check_ray_address(ray_address)  # a cluster that is not there leaves DIR as it was
    d.root.mkdir(parents=True, exist_ok=True)
    with _locked(d):
        if not resumed:
            atomic_write_text(d.marker, json.dumps(spec, indent=1))
        return _drive(d, spec, space, base, trials, evaluation, workers, ray_address, cpus_per_trial, progress)


def _check_args(*, trials: int, objective: str, last: int, direction: str, eval_laps: int, eval_actions: str,
                pruner: str, prune_warmup: int | None, prune_startup: int, workers: int | None,
                cpus_per_trial: float) -> None:
    for name, v, lo in (("--trials", trials, 1), ("--last", last, 1), ("--eval-laps", eval_laps, 1),
                        ("--prune-startup", prune_startup, 0), ("--workers", 1 if workers is None else workers, 1)):
        if not isinstance(v, int) or v < lo:
            raise UserError(f"{name}: expected an integer >= {lo} (got {v!r})")
    if prune_warmup is not None and (not isinstance(prune_warmup, int) or prune_warmup < 1):
        raise UserError(f"--prune-warmup: expected an integer >= 1 [epochs] (got {prune_warmup!r})")
    for option, given, allowed in (("--objective", objective, OBJECTIVES), ("--direction", direction, DIRECTIONS),
                                   ("--pruner", pruner, PRUNERS), ("--eval-actions", eval_actions, EVAL_ACTIONS)):
        if given not in allowed:
            raise UserError(f"{option}: expected one of {', '.join(allowed)} (got {given!r})")
    if not cpus_per_trial > 0:
        raise UserError(f"--cpus-per-trial: must be > 0 (got {cpus_per_trial!r})")


def _reference(d: StudyDir, evaluation: dict[str, Any]) -> float:
    """The rule baseline's time cost [s] on the evaluation scenario (evaluated once per study, in a child)."""
    ref = d.reference
    if not ref.is_evaluation():
        log = d.log("reference_rule")
        rc, _ = run_logged(_reference_job, log, policy="rule", scenario_path=evaluation["scenario"],
                           out_dir=str(ref.root), laps=evaluation["laps"], seed=evaluation["seed"])
        if rc != 0:
            raise SweepError(f"the rule baseline's evaluation failed (exit status {rc}); see {log}")
    return float(read_json(EpisodeDir(ref.root).metrics)["time_cost_s"])


def _drive(d: StudyDir, spec: dict[str, Any], space: dict[str, Param], base: TrainConfig, trials: int,
           evaluation: dict[str, Any] | None, workers: int | None, ray_address: str | None, cpus_per_trial: float,
           progress: bool) -> dict[str, Any]:
    import optuna

    from tprl_sumo.agents.signals import termination_as_interrupt

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t_start = time.perf_counter()
    st = _Study(d, spec, space, base)
    recovered = st.recover()
    if evaluation is not None:
        evaluation = evaluation | {"reference_time_cost_s": _reference(d, evaluation)}
    job = {"metric": spec["metric"], "last": spec["last"], "pruner": spec["pruner"], "evaluation": evaluation}
    ran: dict[int, str] = {}
    running: dict[Future, optuna.trial.Trial] = {}
    ex = JobExecutor(workers or (0 if ray_address else 1), ray_address, cpus_per_trial)
    try:
        with termination_as_interrupt(), tqdm(total=trials, initial=min(st.counted(), trials), unit="trial",
                                              disable=not progress, desc="sweep") as bar:
            while True:
                while not st.errors and len(running) < ex.slots and st.counted() + len(running) < trials:
                    trial = st.ask()
                    cfg = st.config(trial.params).with_overrides({"run.progress": False}, source="sweep")
                    fut = ex.submit(_trial_job, str(d.root), trial.number, job | {"config": cfg.to_dict()})
                    running[fut] = trial
                if not running:
                    break
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    trial = running.pop(fut)
                    rc = result_or_lost(fut, d.log(f"trial_{trial.number}"), 1)  # a lost Ray task: a failure
                    ran[trial.number] = st.conclude(trial, rc)
                    bar.n = min(st.counted(), trials)
                    best = st.best()
                    bar.set_postfix_str(f"trial {trial.number}: {ran[trial.number]}"
                                        + (f"; best {best.value:.4g} (trial {best.number})" if best else ""))
                    bar.refresh()
                    _write_best(st)
    except KeyboardInterrupt:
        if not ex.ray:
            _stop_local_children()
        ex.close()
        for trial in running.values():
            st.conclude(trial, None)
        _write_best(st)
        raise
    finally:
        ex.close()
    best_trial = _write_best(st)
    importance = _write_importance(st)
    from optuna.trial import TrialState

    counts = {s.name.lower(): len(st.trials(s)) for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)}
    summary: dict[str, Any] = {
        "study": str(d.root), "storage": d.url, "trials": trials, "counted": st.counted(), "states": counts,
        "ran": {str(k): v for k, v in ran.items()}, "recovered": {str(k): v for k, v in recovered.items()},
        "best": best_trial, "importance": importance["importances"], "importance_note": importance.get("note"),
        "best_toml": str(d.best) if best_trial else None, "wall_s": round(time.perf_counter() - t_start, 1),
    }
    atomic_write_text(d.summary, json.dumps(summary, indent=1))
    if st.errors:
        logs = ", ".join(f"trial {n} ({d.log(f'trial_{n}')})" for n in st.errors)
        raise SweepError(f"{len(st.errors)} trial(s) failed twice with the same parameters: {logs}; fix the cause "
                         "and run the same command again")
    return summary
