"""Library functions in spawned child processes, their output in a log file.

libsumo runs one simulation per process, so work that needs a simulation of its own while this process holds
one (a greedy episode recorded during training, the jobs of a reproduction) runs in a child. The child maps
errors the way the CLI does (`errors.exit_status`): 0 done, 2 a `UserError` (its message in the log), 130
interrupted, 1 any other exception (its traceback in the log). On Linux a child ends with the process that
started it, even one killed with SIGKILL (`die_with_parent`).
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tprl_sumo.errors import exit_status

__all__ = ["ChildJob", "die_with_parent", "start_child", "stop_process"]


class ChildJob:
    """A running child: `wait()` for its exit status, `poll()` without blocking."""

    def __init__(self, process: multiprocessing.process.BaseProcess, log: Path) -> None:
        self.process = process
        self.log = log

    def poll(self) -> int | None:
        """The exit status, or None while it runs."""
        return None if self.process.is_alive() else self._status()

    def wait(self) -> int:
        """Block until the child ends; its exit status."""
        self.process.join()
        return self._status()

    def _status(self) -> int:
        code = self.process.exitcode
        if code is None:
            return -1
        return 128 - code if code < 0 else code  # killed by signal k: 128 + k, as a shell reports it


def die_with_parent(parent: int) -> None:
    """Have the kernel SIGKILL this process when `parent` (the pid that started it) ends, on Linux; elsewhere
    nothing. A driver killed with SIGKILL (`kill -9`, the OOM killer) must not leave children that go on writing
    into the run, trial or episode files its resume writes again. If `parent` has already ended (it died before
    the prctl could take effect: this process was reparented), this process ends at once.

    Linux delivers the signal when the *thread* that started the child ends: start children from a thread that
    outlives them (every caller of `start_child` waits for its child in the thread that started it)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        return  # not fatal: the child only loses this protection
    if os.getppid() != parent:  # the parent ended before the prctl
        os._exit(1)


def start_child(fn: Callable[..., Any], *args: Any, log: Path, **kwargs: Any) -> ChildJob:
    """Run `fn(*args, **kwargs)` (a picklable module-level function) in a new spawned process; its stdout and
    stderr are appended to `log`. The child ends with this process (`die_with_parent`) and with the thread that
    calls this, on Linux: wait for it in the same thread."""
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    proc = multiprocessing.get_context("spawn").Process(
        target=_child_main, args=(functools.partial(fn, *args, **kwargs), str(log), os.getpid()), daemon=False)
    proc.start()
    return ChildJob(proc, log)


def _child_main(call: Callable[[], Any], log: str, parent: int) -> None:
    die_with_parent(parent)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # line-buffered: the log follows the work
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    code = exit_status(call)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)


def stop_process(proc: Any, timeout: float = 10.0) -> None:
    """SIGTERM a `subprocess.Popen`, then SIGKILL it if it has not ended within `timeout` [s]; reaped either way."""
    import subprocess

    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
