"""Shared pytest fixtures: an X display for tests marked `display`.

When DISPLAY is unset and Xvfb is installed (Debian package `xvfb`), one Xvfb server is started for the session
and DISPLAY points to it during each `display` test only (other tests keep the environment they had). Without
either, `display` tests are skipped with the reason. libsumo/sumo-gui without a display exits the whole
process, so never start a GUI outside these tests.
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
from collections.abc import Iterator

import pytest

from tprl_sumo.child_process import stop_process


@pytest.fixture(scope="session")
def x_display() -> Iterator[str]:
    """An X display name: $DISPLAY if set, else a session-wide Xvfb (skips when Xvfb is missing)."""
    existing = os.environ.get("DISPLAY")
    if existing:
        yield existing
        return
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("needs an X display: DISPLAY is unset and Xvfb is not installed (apt-get install xvfb)")
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen(
        [exe, "-displayfd", str(write_fd), "-screen", "0", "1600x1200x24", "-nolisten", "tcp", "-noreset"],
        pass_fds=(write_fd,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    os.close(write_fd)
    number = b""
    try:
        while not number.endswith(b"\n"):  # Xvfb writes the display number once it accepts connections
            ready, _, _ = select.select([read_fd], [], [], 20.0)
            chunk = os.read(read_fd, 16) if ready else b""
            if not chunk:
                proc.kill()
                proc.wait()
                pytest.skip(f"Xvfb did not start (exit status {proc.poll()})")
            number += chunk
    finally:
        os.close(read_fd)
    try:
        yield f":{number.decode().strip()}"
    finally:
        stop_process(proc)


@pytest.fixture(autouse=True)
def _display_for_marked_tests(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests marked `display` run with DISPLAY set (Xvfb if needed); all others are left alone."""
    if request.node.get_closest_marker("display") is None:
        return
    monkeypatch.setenv("DISPLAY", request.getfixturevalue("x_display"))


@pytest.fixture(scope="session")
def ray_cluster():
    """A real 2-node Ray cluster on this machine (1 CPU per node); skips where Ray is not installed."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[test,ray]')")
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()
