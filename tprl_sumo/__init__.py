"""tprl-sumo: rule-obeying lane-change agents (Time-Period RL, hybrid A*, MPC, LTL rules) on SUMO."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tprl-sumo")  # the one version number: pyproject.toml, via the installed metadata
except PackageNotFoundError:  # pragma: no cover - a source tree on sys.path that was never installed
    __version__ = "0+unknown"
