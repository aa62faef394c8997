"""On-disk formats: which files a training run, an evaluated (or recorded) episode and a recording hold, and the
readers of their plain-text files. Every writer and reader of these directories spells the names through here.

Training run (`tprl train --out RUN_DIR`)::

    config.toml            the resolved TrainConfig (what --resume starts from)
    metrics.csv            one row per finished epoch
    tb/                    TensorBoard events (when `tensorboard` is installed)
    checkpoints/latest.pt  state after the last finished epoch; checkpoints/best.pt the best epoch so far
    policy.pt              the final policy (for `load_policy`)
    episodes/epoch_<K>/    a greedy episode recorded at epoch K (an episode directory, below)

Episode directory (`tprl evaluate --out DIR`, and each `episodes/epoch_<K>/`)::

    metrics.json  the paper's test metrics     eval.json    what was evaluated, per-ego details
    trace.csv     per simulation step and ego  events.json  violations, commands, lane changes, brakes
    plans.json    accepted lane-change plans   recording/   a recording (below)

Recording (`tprl scenario run --record DIR`, and `recording/` above)::

    steps.csv  one row per present vehicle per step   fcd.xml       SUMO's floating car data
    meta.json  scenario, net, seed, vehicles, collisions   scenario.toml a copy of the scenario file

Study (`tprl sweep --study DIR`)::

    sweep.json       the sweep's settings (a resumed sweep must match)   study.db   Optuna's SQLite storage
    trials/<n>/      trial n's training run dir (above) + trial.json (its outcome) + eval/ (--objective eval)
    logs/trial_<n>.log  its child process's output   reference_rule/  the rule baseline's evaluation (eval)
    best.toml        the best trial's full TrainConfig   importance.json   parameter importances
    summary.json     the closing summary              sweep.lock       held while a sweep runs
"""

from __future__ import annotations

import csv
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

__all__ = ["RunDir", "EpisodeDir", "RecordingDir", "StudyDir", "EPISODE_SIDE_FILES", "read_json", "read_csv_rows",
           "read_toml"]

_EPOCH_DIR = re.compile(r"^epoch_(\d+)$")


@dataclass(frozen=True)
class RecordingDir:
    """A recording: the world's per-step table beside SUMO's FCD output."""

    root: Path

    @property
    def steps(self) -> Path:
        return self.root / "steps.csv"

    @property
    def fcd(self) -> Path:
        return self.root / "fcd.xml"

    @property
    def meta(self) -> Path:
        return self.root / "meta.json"

    @property
    def scenario(self) -> Path:
        return self.root / "scenario.toml"

    def exists(self) -> bool:
        """steps.csv and meta.json are there (the two files a replay needs)."""
        return self.steps.is_file() and self.meta.is_file()


#: the files of an episode directory that a replay bundle takes beside the recording
EPISODE_SIDE_FILES = ("trace.csv", "events.json", "plans.json", "metrics.json")


@dataclass(frozen=True)
class EpisodeDir:
    """One evaluated episode: test metrics, what was evaluated, the per-step trace, events, plans, recording."""

    root: Path

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.json"

    @property
    def info(self) -> Path:
        return self.root / "eval.json"

    @property
    def trace(self) -> Path:
        return self.root / "trace.csv"

    @property
    def events(self) -> Path:
        return self.root / "events.json"

    @property
    def plans(self) -> Path:
        return self.root / "plans.json"

    @property
    def recording(self) -> RecordingDir:
        return RecordingDir(self.root / "recording")

    def is_evaluation(self) -> bool:
        """metrics.json and eval.json are there (a finished evaluation: it is written atomically)."""
        return self.metrics.is_file() and self.info.is_file()


@dataclass(frozen=True)
class RunDir:
    """A training run directory."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def collectors(self) -> Path:
        """Where the rollout workers run (index, pid, node), rewritten when one is replaced."""
        return self.root / "collectors.json"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def latest(self) -> Path:
        return self.checkpoints / "latest.pt"

    @property
    def best(self) -> Path:
        return self.checkpoints / "best.pt"

    @property
    def policy(self) -> Path:
        return self.root / "policy.pt"

    @property
    def summary(self) -> Path:
        """The finished run in one JSON: epochs, simulation steps, wall time [s] and the processes it used."""
        return self.root / "summary.json"

    @property
    def tb(self) -> Path:
        return self.root / "tb"

    @property
    def episodes(self) -> Path:
        return self.root / "episodes"

    def episode(self, epoch: int) -> EpisodeDir:
        """The episode recorded at `epoch`."""
        return EpisodeDir(self.episodes / f"epoch_{epoch}")

    def recorded_epochs(self) -> list[int]:
        """Epochs with a recorded episode directory, ascending."""
        if not self.episodes.is_dir():
            return []
        found = (_EPOCH_DIR.match(p.name) for p in self.episodes.iterdir() if p.is_dir())
        return sorted(int(m.group(1)) for m in found if m)

    def is_run(self) -> bool:
        """metrics.csv and config.toml are there."""
        return self.metrics.is_file() and self.config.is_file()

    def finished_epochs(self) -> int:
        """Complete rows of metrics.csv (0 when there is none)."""
        return len(read_csv_rows(self.metrics)) if self.metrics.is_file() else 0

    def is_finished(self, epochs: int) -> bool:
        """The final policy is written and metrics.csv holds at least `epochs` rows."""
        return self.policy.is_file() and self.finished_epochs() >= epochs


@dataclass(frozen=True)
class StudyDir:
    """A hyperparameter sweep: Optuna's database, one run directory per trial, the best config."""

    root: Path

    @property
    def marker(self) -> Path:
        return self.root / "sweep.json"

    @property
    def db(self) -> Path:
        return self.root / "study.db"

    @property
    def url(self) -> str:
        """The SQLAlchemy URL of `db` (absolute, so child processes anywhere find it)."""
        return f"sqlite:///{self.db.resolve()}"

    @property
    def lock(self) -> Path:
        return self.root / "sweep.lock"

    @property
    def trials(self) -> Path:
        return self.root / "trials"

    def trial(self, number: int) -> RunDir:
        """Trial `number`'s run directory."""
        return RunDir(self.trials / str(number))

    def outcome(self, number: int) -> Path:
        """Trial `number`'s outcome (state, value, epochs), written by its child process when it ends."""
        return self.trials / str(number) / "trial.json"

    def evaluation(self, number: int) -> EpisodeDir:
        """Trial `number`'s evaluation (`--objective eval`)."""
        return EpisodeDir(self.trials / str(number) / "eval")

    def log(self, name: str) -> Path:
        return self.root / "logs" / f"{name}.log"

    @property
    def reference(self) -> EpisodeDir:
        """The rule baseline's evaluation that `--objective eval` normalises time by."""
        return EpisodeDir(self.root / "reference_rule")

    @property
    def best(self) -> Path:
        return self.root / "best.toml"

    @property
    def importance(self) -> Path:
        return self.root / "importance.json"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"


def read_json(path: Path) -> Any:
    """A JSON file's value (raises OSError / ValueError for the caller to name the file)."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file with a header, as strings; a last row torn by a kill (no newline) is dropped."""
    text = Path(path).read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    return list(csv.DictReader(lines))


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's table."""
    return tomllib.loads(Path(path).read_text(encoding="utf-8"))
