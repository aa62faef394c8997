"""The package as a user installs it: version, built-in scenarios by name from any directory, public surfaces,
on-disk layout readers, child processes, and a CLI that starts without loading torch or SUMO."""

from __future__ import annotations

import importlib
import importlib.metadata
import subprocess
import sys
from pathlib import Path

import pytest

import tprl_sumo
from tprl_sumo import scenario
from tprl_sumo.child_process import start_child
from tprl_sumo.cli import main
from tprl_sumo.data import NETS_DIR, SCENARIOS_DIR
from tprl_sumo.errors import ScenarioError, UserError
from tprl_sumo.layout import RunDir

SUBPACKAGES = ("agents", "authoring", "envs", "evaluation", "planning", "replay", "rules", "sim")


def test_version_comes_from_the_installed_metadata():
    assert tprl_sumo.__version__ == importlib.metadata.version("tprl-sumo")
    toml = (Path(__file__).resolve().parent.parent / "pyproject.toml").read_text()
    assert f'version = "{tprl_sumo.__version__}"' in toml


def test_package_data_holds_the_nets_and_scenarios():
    assert (NETS_DIR / "oval" / "oval.net.xml").is_file() and (NETS_DIR / "crossroad" / "crossroad.nod.xml").is_file()
    assert {"oval_train", "crossroad_test"} <= set(scenario.builtin_names())
    assert SCENARIOS_DIR.parent.parent == Path(tprl_sumo.__file__).resolve().parent


def test_scenarios_by_name_or_path_from_any_directory(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    by_name = scenario.load("oval_train")
    assert by_name.path == SCENARIOS_DIR / "oval_train.toml"
    assert scenario.load("scenarios/crossroad_test.toml").path == SCENARIOS_DIR / "crossroad_test.toml"
    assert scenario.load(SCENARIOS_DIR / "oval_two_egos.toml").name == "oval_two_egos"
    own = tmp_path / "oval_train.toml"  # a file in the working directory wins over the built-in name
    own.write_text((SCENARIOS_DIR / "oval_train.toml").read_text().replace('name = "oval_train"', 'name = "mine"'))
    assert scenario.load("oval_train.toml").name == "mine"
    with pytest.raises(ScenarioError, match="built-in scenarios: .*oval_train"):
        scenario.load("no_such_scenario")
    assert main(["scenario", "check", "oval_train", "crossroad_test"]) == 0
    assert "oval_train: ok" in capsys.readouterr().out


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_every_public_name_of_a_subpackage_resolves(name):
    pkg = importlib.import_module(f"tprl_sumo.{name}")
    assert pkg.__all__ and pkg.__doc__
    for attr in pkg.__all__:
        assert getattr(pkg, attr) is not None, f"tprl_sumo.{name}.{attr}"
    with pytest.raises(AttributeError):
        _ = pkg.no_such_name
    assert not [a for a in pkg.__all__ if a.startswith("bench")], "benchmarks live in tprl_sumo.bench"


def test_cli_starts_without_torch_or_sumo():
    code = ("import sys, tprl_sumo.cli; tprl_sumo.cli.build_parser(); "
            "print(sorted(m for m in ('torch', 'torchrl', 'libsumo', 'pettingzoo') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_run_dir_reader_drops_a_row_torn_by_a_kill(tmp_path):
    run = RunDir(tmp_path)
    run.metrics.write_text("epoch,ep_return\n1,0.5\n2,0.7\n3,0.")
    assert run.finished_epochs() == 2 and not run.is_finished(2)
    run.policy.write_bytes(b"x")
    assert run.is_finished(2) and not run.is_finished(3)


def _ok(path: str) -> None:
    Path(path).write_text("done")
    print("child says hello")


def _bad_input() -> None:
    raise UserError("field x: expected a number")


def _crash() -> None:
    raise RuntimeError("boom")


def test_child_process_exit_status_and_log(tmp_path):
    log = tmp_path / "logs" / "job.log"
    assert start_child(_ok, str(tmp_path / "out.txt"), log=log).wait() == 0
    assert (tmp_path / "out.txt").read_text() == "done" and "child says hello" in log.read_text()
    assert start_child(_bad_input, log=log).wait() == 2
    assert "tprl: error: field x: expected a number" in log.read_text()
    assert start_child(_crash, log=log).wait() == 1
    assert "RuntimeError: boom" in log.read_text()


def _gone(pid: int) -> bool:
    """Process `pid` has ended (a zombie counts: the kernel has stopped it, only its reaping is left)."""
    try:
        return "State:\tZ" in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True


def _poll(done, timeout: float) -> bool:
    """`done()` within `timeout` [s], polling."""
    import time

    t0 = time.monotonic()
    while not done() and time.monotonic() - t0 < timeout:
        time.sleep(0.1)
    return done()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_child_ends_with_its_sigkilled_parent(tmp_path):
    """A driver SIGKILLed while its `start_child` child sleeps: the child must not go on (a sweep or reproduce
    resume would run its job again beside it, into the same files)."""
    import os
    import signal

    log = tmp_path / "child.log"
    script = ("import sys, time\nfrom tprl_sumo.child_process import start_child\n"
              "job = start_child(time.sleep, 600, log=sys.argv[1])\nprint(job.process.pid, flush=True)\njob.wait()")
    driver = subprocess.Popen([sys.executable, "-c", script, str(log)], stdout=subprocess.PIPE, text=True)
    try:
        child = int(driver.stdout.readline())  # type: ignore[union-attr]
    except BaseException:
        driver.kill()
        driver.wait()
        raise

    def logging() -> bool:  # its stdout is the log once `_child_main` is past the prctl
        try:
            return os.readlink(f"/proc/{child}/fd/1") == str(log)
        except OSError:
            return False

    try:
        assert _poll(logging, 120), "the child did not start"
    finally:
        driver.kill()
        driver.wait()
        driver.stdout.close()  # type: ignore[union-attr]
    try:
        assert _poll(lambda: _gone(child), 10), "the child outlived its SIGKILLed parent"
    finally:
        if not _gone(child):
            os.kill(child, signal.SIGKILL)


def test_a_child_whose_parent_already_ended_ends_at_once():
    """The parent died before the child's prctl (the child was reparented): it ends rather than run on."""
    res = subprocess.run([sys.executable, "-c", "from tprl_sumo.child_process import die_with_parent\n"
                          "die_with_parent(-1)\nprint('ran on')"], capture_output=True, text=True, timeout=120)
    assert (res.returncode, res.stdout) == ((1, "") if sys.platform.startswith("linux") else (0, "ran on\n"))


def test_architecture_doc_names_every_module():
    """docs/architecture.md has one line per module: a new module without its line fails here."""
    root = Path(tprl_sumo.__file__).resolve().parent
    doc = (root.parent / "docs" / "architecture.md").read_text()
    missing = []
    for f in sorted(root.rglob("*.py")):
        if f.name in ("__init__.py", "__main__.py"):
            continue
        grouped = f.parent.name in ("bench", "cli")  # listed by stem on their package's line
        if (f.stem if grouped else f.name) not in doc:
            missing.append(str(f.relative_to(root)))
    assert not missing, f"docs/architecture.md does not list {missing}"
