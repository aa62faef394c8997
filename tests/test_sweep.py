"""`tprl sweep` on the real oval with tiny trials (2 epochs of 600 sim steps): the study database, best.toml that
`tprl train --config` takes, importances, refusing other settings and bad spaces (exit 2, the directory left
alone), pruning, resuming after a SIGKILL, two trials at once, the eval objective and Ray (slow)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from tprl_sumo.agents.config import TrainConfig, load_config
from tprl_sumo.cli import main
from tprl_sumo.data import SCENARIOS_DIR
from tprl_sumo.errors import UserError
from tprl_sumo.evaluation.sweep import STUDY_NAME, eval_score, running_objective
from tprl_sumo.evaluation.sweep_space import check_space, default_space
from tprl_sumo.layout import RunDir, StudyDir

TINY = ["--epochs", "2", "--steps-per-epoch", "600", "--max-episode-time", "20", "--last", "2", "--no-progress"]


def _sweep(study: Path, trials: int, *extra: str) -> list[str]:
    return ["sweep", "--study", str(study), "--trials", str(trials), *TINY, *extra]


def _study(study: Path) -> optuna.Study:
    return optuna.load_study(study_name=STUDY_NAME, storage=StudyDir(study).url)


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under root with its size and mtime (to show that a refused call wrote nothing)."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


# ------------------------------------------------------------------------------------------- no training
def test_the_built_in_spaces_are_valid_for_both_algos():
    for algo in ("ppo", "ddqn"):
        base = TrainConfig().with_overrides({"run.algo": algo})
        space = default_space(base)
        assert space and all(k.startswith((algo + ".", "run.")) for k in space)
    ddqn = default_space(TrainConfig().with_overrides({"run.algo": "ddqn", "run.epochs": 10}))
    anneal = ddqn["ddqn.eps_anneal_sim_steps"]  # 5 % to 50 % of 10 x 20000 sim steps
    assert (anneal.kind, anneal.low, anneal.high) == ("int", 10000, 100000)
    tuned = default_space(load_config("tuned"))  # the reward scale around the base's (1/300 there), not 1
    rs = tuned["run.reward_scale"]
    assert rs.log and rs.low == pytest.approx(0.00033) and rs.high == pytest.approx(0.033)


def test_list_choices_round_trip_through_optuna():
    base = TrainConfig()
    space = check_space({"ppo.hidden": {"choices": [[64, 32], [32, 32]]}, "ppo.train_iters": {"low": 5, "high": 9},
                         "ppo.activation": {"choices": ["tanh", "relu"]}}, base, "test")
    p = space["ppo.hidden"]
    raw = p.distribution().choices[1]
    assert isinstance(raw, str) and p.value(raw) == [32, 32]
    assert space["ppo.train_iters"].kind == "int"  # an int key gives an int range without int = true
    assert base.with_overrides({"ppo.hidden": p.value(raw)}).ppo.hidden == [32, 32]


def test_running_objective_and_eval_score():
    rows = [{"m": "1.0"}, {"m": ""}, {"m": "3.0"}, {"m": "5.0"}]
    assert running_objective(rows, "m", 2) == 4.0
    assert running_objective(rows, "m", 3) == 4.0  # the empty cell does not count
    assert math.isnan(running_objective(rows[:2], "m", 1))
    metrics = {"time_cost_s": 150.0, "rule_compliance": {"R1": 0.85, "R2": 1.0}, "collisions": 1,
               "off_road_steps": 0, "emergency_brake_rate": 0.5}
    score, terms = eval_score(metrics, reference_time_cost_s=100.0)
    assert terms == pytest.approx({"time": -1.5, "compliance": -0.5, "collisions": -2.0, "off_road": 0.0,
                                   "emergency_brakes": -0.05})
    assert score == pytest.approx(-4.05)
    assert eval_score(metrics | {"rule_compliance": {"R1": 0.99}, "collisions": 0, "emergency_brake_rate": 0},
                      100.0)[0] == pytest.approx(-1.5)


@pytest.mark.parametrize("space, named", [
    ('"ppo.clipp" = {low = 0.1, high = 0.2}', "ppo.clipp: not a config key"),
    ('"ppo.clip" = {low = 0.3, high = 0.2}', "ppo.clip: expected low < high"),
    ('"ppo.clip" = {low = 0.1, high = 1.5}', "ppo.clip: 1.5 is not a valid value"),
    ('"ppo.policy_lr" = {low = 0.0, high = 0.1, log = true}', "ppo.policy_lr: log = true needs low > 0"),
    ('"ppo.clip" = {low = 0.1, high = 0.2, int = true}', "ppo.clip: int = true, but ppo.clip is a number"),
    ('"ppo.train_iters" = {low = 1.5, high = 9}', "ppo.train_iters: ppo.train_iters is an integer"),
    ('"ppo.activation" = {choices = ["tanh", "sigmoid"]}', "ppo.activation: 'sigmoid' is not a valid value"),
    ('"ppo.activation" = {low = 1, high = 2}', "ppo.activation: a str key takes {choices"),
    ('"ppo.clip" = {low = 0.1, hi = 0.2}', "ppo.clip: unknown field(s) hi"),
    ('"ddqn.lr" = {low = 1e-4, high = 1e-3}', "ddqn.lr: does nothing with --algo ppo"),
    ('"run.seed" = {low = 0, high = 9}', "run.seed: set by the sweep's --seed option"),
    ('"env.workers" = {low = 1, high = 2}', "env.workers: says how a run executes"),
    ('"ppo.clip" = 0.2', "ppo.clip: expected a table"),
    ("ppo.clip = {low = ", "not valid TOML"),
    ("", "no parameters"),
])
def test_a_bad_space_file_exits_2_naming_the_key(tmp_path, capsys, space, named):
    f = tmp_path / "space.toml"
    f.write_text(space + "\n")
    assert main(_sweep(tmp_path / "study", 2, "--space", str(f))) == 2
    err = capsys.readouterr().err
    assert named in err and str(f) in err
    assert not (tmp_path / "study").exists()


def test_other_bad_input_exits_2_before_anything_is_written(tmp_path, capsys):
    study = tmp_path / "study"
    space = tmp_path / "space.toml"
    space.write_text('[ppo]\nclip = {low = 0.1, high = 0.3}\n')  # a [ppo] table is the same as "ppo.clip"
    renamed = tmp_path / "renamed_rules.toml"
    renamed.write_text((SCENARIOS_DIR / "oval_train.toml").read_text().replace('name = "R1"', 'name = "KeepRight"'))
    cases = [
        (["--metric", "ep_R9"], "--metric: 'ep_R9' is not a numeric metrics.csv column"),
        (["--metric", "collector_nodes"], "--metric: 'collector_nodes'"),
        (["--space", str(tmp_path / "missing.toml")], "missing.toml: space file not found"),
        (["--space", str(space), "--set", "ppo.clip=0.1"], "--set ppo.clip: also searched in --space"),
        (["--set", "ppo.clip=7"], "ppo.clip: expected a number in (0, 1)"),
        (["--objective", "eval", "--eval-scenario", str(tmp_path / "nope.toml")], "nope.toml"),
        (["--objective", "eval", "--eval-scenario", str(renamed)], "lacks the training scenario's rules ['R1']"),
    ]
    for extra, named in cases:
        assert main(_sweep(study, 2, *extra)) == 2, extra
        assert named in capsys.readouterr().err, extra
        assert not study.exists()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x.txt").write_text("keep me")
    assert main(_sweep(foreign, 2)) == 2
    assert "is not a tprl sweep" in capsys.readouterr().err
    assert [p.name for p in foreign.iterdir()] == ["x.txt"]


def test_a_second_sweep_on_the_same_directory_is_refused(tmp_path, capsys):
    study = tmp_path / "study"
    study.mkdir()
    with open(StudyDir(study).lock, "a+") as held:  # as a running sweep holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(_sweep(study, 2)) == 2
    assert "another tprl sweep is running on it" in capsys.readouterr().err
    assert not StudyDir(study).marker.exists()


def test_proposals_depend_on_the_seed_and_history_only_not_on_an_interruption(tmp_path):
    """The driver's ask/tell without trainings: a sweep whose trial 1 was interrupted (and re-queued) proposes
    for its next fresh trial what an uninterrupted sweep proposed for its trial 2; another seed does not."""
    from tprl_sumo.evaluation.sweep import _Study

    base = TrainConfig()
    space = check_space({"ppo.clip": {"low": 0.1, "high": 0.3}, "ppo.train_iters": {"low": 5, "high": 50}}, base, "t")

    def study(name: str, seed: int) -> _Study:
        d = StudyDir(tmp_path / name)
        d.root.mkdir()
        return _Study(d, {"seed": seed, "direction": "maximize", "pruner": {"kind": "none"}}, space, base)

    plain = study("plain", 0)
    for value in (1.0, 2.0, 3.0):
        t = plain.ask()
        plain.study.tell(t, value)
    resumed = study("resumed", 0)
    t = resumed.ask()
    resumed.study.tell(t, 1.0)
    cut = resumed.ask()
    resumed._requeue(cut, "interrupted", "test")  # as a kill and a resume leave it
    again = resumed.ask()
    assert again.params == cut.params and again.user_attrs["requeued_from"] == 1
    resumed.study.tell(again, 2.0)
    fresh = resumed.ask()
    assert fresh.params == plain.study.trials[2].params and fresh.number == 3
    other = study("other", 1)
    assert other.ask().params != plain.study.trials[0].params


def test_a_trial_killed_while_its_parameters_were_drawn_is_failed_not_requeued(tmp_path):
    """A kill between Optuna's ask and its last suggest leaves a RUNNING trial with part of the parameters: the
    resumed driver fails it without queuing the part, and proposes what an uninterrupted sweep proposes."""
    from tprl_sumo.evaluation.sweep import _Study

    base = TrainConfig()
    space = check_space({"ppo.clip": {"low": 0.1, "high": 0.3}, "ppo.train_iters": {"low": 5, "high": 50}}, base, "t")
    spec = {"seed": 0, "direction": "maximize", "pruner": {"kind": "none"}}

    def study(name: str) -> _Study:
        d = StudyDir(tmp_path / name)
        d.root.mkdir(exist_ok=True)
        return _Study(d, spec, space, base)

    plain = study("plain")
    first = plain.ask()
    plain.study.tell(first, 1.0)
    cut = study("cut")
    t = cut.ask()
    cut.study.tell(t, 1.0)
    half = cut.study.ask()  # as the kill left it: one of the two parameters written
    half.suggest_float("ppo.clip", 0.1, 0.3)
    resumed = study("cut")
    assert resumed.recover() == {1: "interrupted"}
    dropped = resumed.study.trials[1]
    assert dropped.state == TrialState.FAIL and dropped.user_attrs["unproposed"] is True
    nxt = resumed.ask()
    assert nxt.number == 2 and "requeued_from" not in nxt.user_attrs and set(nxt.params) == set(space)
    assert nxt.params == plain.ask().params
    # a queued trial (re-queued after an interruption) killed the same way keeps its parameters: queued again
    resumed._requeue(nxt, "interrupted", "test")
    whole = dict(nxt.params)
    again = resumed.study.ask()  # takes the queued trial; as a kill left it: one of its two parameters written
    again.suggest_float("ppo.clip", 0.1, 0.3)
    third = study("cut")
    assert third.recover() == {again.number: "interrupted"}
    assert third.study.trials[again.number].user_attrs["unproposed"] is False
    back = third.ask()
    assert back.params == whole and back.user_attrs["requeued_from"] == nxt.number


def test_a_write_that_finds_the_database_locked_is_tried_again(tmp_path):
    """Another process holds SQLite's write lock for 1.5 s; with a 0.1 s busy timeout the first attempt fails
    with 'database is locked' and a later one succeeds (the sweep uses 60 s and up to 4 attempts)."""
    import sqlite3
    import threading

    from tprl_sumo.evaluation.sweep import _retrying, _storage

    url = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(storage=_storage(url), study_name=STUDY_NAME)
    number = study.ask().number
    storage = _storage(url, timeout_s=0.1)
    tid = storage.get_trial_id_from_study_id_trial_number(storage.get_study_id_from_name(STUDY_NAME), number)
    holder = sqlite3.connect(tmp_path / "study.db", isolation_level=None, check_same_thread=False)
    holder.execute("BEGIN EXCLUSIVE")
    release = threading.Timer(1.5, lambda: holder.execute("COMMIT"))
    release.start()
    with pytest.raises(optuna.exceptions.StorageInternalError, match="during the commit"):
        storage.set_trial_user_attr(tid, "first", 1)  # what a single attempt gets
    t0 = time.monotonic()
    _retrying(storage.set_trial_user_attr, tid, "k", "v")
    release.join()
    holder.close()
    assert time.monotonic() - t0 > 0.5 and _study_at(url).trials[0].user_attrs == {"k": "v"}


def _study_at(url: str) -> optuna.Study:
    return optuna.load_study(study_name=STUDY_NAME, storage=url)


# ------------------------------------------------------------------------------------------- real trials
@pytest.mark.slow  # about 20 s on an idle machine, 45 s on a busy one
def test_a_tiny_sweep_writes_its_study_and_a_best_config_that_train_takes(tmp_path, capsys):
    study = tmp_path / "study"
    d = StudyDir(study)
    assert main(_sweep(study, 2)) == 0
    out = capsys.readouterr().out
    assert d.db.read_bytes()[:16] == b"SQLite format 3\x00"
    s = _study(study)
    assert [t.state for t in s.trials] == [TrialState.COMPLETE] * 2
    for t in s.trials:
        assert RunDir(d.trial(t.number).root).is_finished(2)  # each trial is a normal, finished run dir
        assert json.loads(d.outcome(t.number).read_text())["value"] == t.value
    space = default_space(TrainConfig())
    assert set(s.trials[0].params) == set(space)
    assert s.trials[0].params != s.trials[1].params
    imp = json.loads(d.importance.read_text())
    assert set(imp["importances"]) == set(space) and imp["complete_trials"] == 2
    best = s.best_trial
    for line in (f"best trial: {best.number}", "parameter importance", f"best config: {d.best}",
                 f"tprl train --config {d.best} --out"):
        assert line in out

    # best.toml is the best trial's full config: `tprl train --config` takes it as it is
    assert main(["train", "--config", str(d.best), "--out", str(tmp_path / "run"), "--print-config"]) == 0
    (tmp_path / "printed.toml").write_text(capsys.readouterr().out)
    printed = load_config(tmp_path / "printed.toml")
    assert printed.ppo.policy_lr == best.params["ppo.policy_lr"] and printed.run.epochs == 2
    trained = load_config(d.trial(best.number).config)
    assert printed.diff(trained) == {"run.progress": (True, False)}  # trials run without a bar

    # the same command again: nothing left to run
    assert main(_sweep(study, 2)) == 0
    assert json.loads(d.summary.read_text())["ran"] == {}

    # other settings on the same directory: exit 2 naming the fields, nothing written
    before = _snapshot(study)
    capsys.readouterr()
    assert main(_sweep(study, 2, "--variant", "no-skip")) == 2
    assert "variant: it has 'tprl', asked 'no-skip'" in capsys.readouterr().err
    assert main(_sweep(study, 2, "--set", "ppo.hidden=[32,32]", "--metric", "ep_return")) == 2
    err = capsys.readouterr().err
    assert "metric: it has 'step_reward_per_ksim', asked 'ep_return'" in err and "ppo.hidden" in err
    space_file = tmp_path / "space.toml"
    space_file.write_text('"ppo.clip" = {low = 0.1, high = 0.3}\n')
    assert main(_sweep(study, 2, "--space", str(space_file))) == 2
    assert "search space ppo.policy_lr" in capsys.readouterr().err
    assert _snapshot(study) == before


def test_pruning_stops_a_trial_below_the_median_after_the_warmup(tmp_path):
    """One real trial, then two better ones inserted through Optuna's API on the same storage: the next real
    trial reports 0 at epoch 1, below their median, and stops there with an intact run dir."""
    study = tmp_path / "study"
    d = StudyDir(study)
    args = _sweep(study, 1, "--prune-startup", "3", "--prune-warmup", "1")
    assert main(args) == 0
    s = _study(study)
    first = s.trials[0]
    assert first.state == TrialState.COMPLETE and first.intermediate_values == {1: 0.0, 2: 0.0}
    for _ in range(2):
        s.add_trial(optuna.trial.create_trial(params=first.params, distributions=first.distributions, value=100.0,
                                              intermediate_values={1: 100.0, 2: 100.0}))
    args[args.index("--trials") + 1] = "4"
    assert main(args) == 0
    pruned = _study(study).trials[3]
    assert pruned.state == TrialState.PRUNED and pruned.last_step == 1 and pruned.user_attrs["outcome"] == "pruned"
    run = d.trial(3)
    assert run.finished_epochs() == 1 and run.policy.is_file() and run.latest.is_file()
    assert json.loads(d.outcome(3).read_text())["state"] == "pruned"
    assert main(["train", "--out", str(run.root), "--resume", "--no-progress"]) == 0  # intact: it resumes
    assert run.is_finished(2)


def test_two_workers_run_two_trials_at_once(tmp_path, capsys):
    study = tmp_path / "study"
    d = StudyDir(study)
    assert main(_sweep(study, 2, "--workers", "2")) == 0
    a, b = _study(study).trials
    assert a.state == b.state == TrialState.COMPLETE
    assert a.datetime_start < b.datetime_complete and b.datetime_start < a.datetime_complete  # they overlapped
    for t in (a, b):
        assert RunDir(d.trial(t.number).root).is_finished(2)
    assert json.loads(d.importance.read_text())["complete_trials"] == 2
    capsys.readouterr()
    assert main(["train", "--config", str(d.best), "--out", str(tmp_path / "run"), "--print-config"]) == 0
    (tmp_path / "printed.toml").write_text(capsys.readouterr().out)
    assert load_config(tmp_path / "printed.toml").ppo.clip == _study(study).best_trial.params["ppo.clip"]


def _trial_states(study: Path) -> list[tuple[int, str]]:
    """(number, state) of every trial, read straight from the SQLite file (no Optuna: a cheap read that holds no
    lock for long, so polling it does not slow the sweep's writes)."""
    import sqlite3

    db = StudyDir(study).db
    if not db.is_file():
        return []
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)) as con:
            return [(int(n), str(s)) for n, s in con.execute("SELECT number, state FROM trials ORDER BY number")]
    except sqlite3.OperationalError:
        return []  # the schema is being created, or a writer holds the lock: try again


def _group_alive(pgid: int) -> list[int]:
    """The processes of process group `pgid` that have not ended (zombies excluded), from /proc."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)": state, ppid, pgrp, ...
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive.append(int(stat.parent.name))
    return alive


@pytest.mark.slow
def test_a_killed_sweep_resumes_keeping_its_finished_trials(tmp_path):
    """SIGKILL the sweep's driver alone once a trial is complete and a later one runs: its trial process ends
    with it (Linux; it would otherwise train on beside the resume); the same command keeps the complete one,
    fails the running one as interrupted, retrains its parameters as a new trial and reaches N = 3."""
    study = tmp_path / "study"
    args = _sweep(study, 3)
    err = tmp_path / "driver.err"
    with err.open("w") as fh:
        driver = subprocess.Popen([sys.executable, "-m", "tprl_sumo.cli", *args], start_new_session=True,
                                  stdout=subprocess.DEVNULL, stderr=fh)
    running = None
    try:
        t0 = time.monotonic()
        while running is None:
            states = _trial_states(study)
            done = [n for n, s in states if s == "COMPLETE"]
            later = [n for n, s in states if s == "RUNNING" and done and n > done[0]
                     and StudyDir(study).log(f"trial_{n}").is_file()]  # its child started: all parameters drawn
            if later:
                running = later[0]
                break
            if driver.poll() is not None or time.monotonic() - t0 > 600:
                logs = {p.name: p.read_text()[-2000:] for p in StudyDir(study).root.rglob("*.log")}
                pytest.fail(f"no complete trial followed by a running one: states {states}, driver exit "
                            f"{driver.poll()}, stderr {err.read_text()[-3000:]!r}, logs {logs}")
            time.sleep(0.2)
    finally:
        driver.kill()  # the driver only (a `kill -9 PID`): its trial process must end by itself
        driver.wait()
    try:
        if sys.platform.startswith("linux"):
            t0 = time.monotonic()
            while _group_alive(driver.pid) and time.monotonic() - t0 < 10:
                time.sleep(0.1)
            assert not _group_alive(driver.pid), "the trial process outlived its SIGKILLed sweep"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(driver.pid, signal.SIGKILL)  # whatever is left
    study_before = _study(study)
    kept_before = {t.number: t for t in study_before.trials if t.state == TrialState.COMPLETE}
    metrics_before = {n: StudyDir(study).trial(n).metrics.stat().st_mtime_ns for n in kept_before}
    assert main(args) == 0
    trials = _study(study).trials
    for n, before in kept_before.items():
        kept = trials[n]
        assert (kept.state, kept.value, kept.datetime_complete) == (TrialState.COMPLETE, before.value,
                                                                     before.datetime_complete)
        assert StudyDir(study).trial(n).metrics.stat().st_mtime_ns == metrics_before[n]  # not trained again
    assert trials[running].state == TrialState.FAIL and trials[running].user_attrs["outcome"] == "interrupted"
    again = [t for t in trials if t.user_attrs.get("requeued_from") == running]
    assert len(again) == 1 and again[0].params == trials[running].params and again[0].state == TrialState.COMPLETE
    assert sum(t.state == TrialState.COMPLETE for t in trials) == 3
    summary = json.loads(StudyDir(study).summary.read_text())
    assert summary["recovered"] == {str(running): "interrupted"} and summary["counted"] == 3


@pytest.mark.slow
def test_the_eval_objective_scores_each_trial_from_its_evaluation(tmp_path):
    study = tmp_path / "study"
    d = StudyDir(study)
    assert main(_sweep(study, 2, "--objective", "eval", "--eval-laps", "1", "--workers", "2")) == 0
    ref = json.loads(d.reference.metrics.read_text())
    for t in _study(study).trials:
        assert t.state == TrialState.COMPLETE
        ev = d.evaluation(t.number)
        assert ev.is_evaluation() and json.loads(ev.info.read_text())["laps"] == 1
        score, terms = eval_score(json.loads(ev.metrics.read_text()), ref["time_cost_s"])
        assert t.value == pytest.approx(score) and t.user_attrs["eval_terms"] == pytest.approx(terms)
        assert t.intermediate_values  # pruning still sees the training metric
    assert json.loads(d.marker.read_text())["eval_score"]["compliance_floor"] == 0.95


@pytest.mark.slow
def test_trials_as_ray_tasks(ray_cluster, tmp_path):
    study = tmp_path / "study"
    assert main(_sweep(study, 2, "--ray", ray_cluster.address)) == 0
    trials = _study(study).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    for t in trials:
        assert RunDir(StudyDir(study).trial(t.number).root).is_finished(2)


def test_library_refuses_a_searched_key_that_the_algo_does_not_use():
    with pytest.raises(UserError, match="ppo.clip: does nothing with --algo ddqn"):
        check_space({"ppo.clip": {"low": 0.1, "high": 0.2}}, TrainConfig().with_overrides({"run.algo": "ddqn"}),
                    "test")
