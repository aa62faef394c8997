"""Files shipped inside the package: the built-in nets (plain-XML sources + built ``*.net.xml``), scenarios and
the rule catalogue and the training presets.

Read through :mod:`importlib.resources`, so an installed wheel needs no checkout. SUMO reads files by path, so
the package must be installed as files on disk (what pip does), not zipped.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["NETS_DIR", "SCENARIOS_DIR", "RULES_DIR", "CONFIGS_DIR"]


def _directory(name: str) -> Path:
    path = Path(str(files(__name__) / name))
    if not path.is_dir():  # pragma: no cover - only a zipped or broken install gets here
        raise RuntimeError(f"tprl_sumo package data {name!r} not found at {path}: reinstall tprl-sumo")
    return path


#: built-in nets: ``<name>/<name>.{nod,edg,con,net}.xml`` and ``<name>/routes.toml``
NETS_DIR: Path = _directory("sumo_nets")
#: built-in scenarios: ``<name>.toml``, loadable by name (``scenario.load("oval_train")``)
SCENARIOS_DIR: Path = _directory("scenarios")
#: the rule catalogue: ``catalogue.toml`` (`tprl_sumo.catalogue`)
RULES_DIR: Path = _directory("rules")
#: built-in training configs (presets): ``<name>.toml``, loadable by name (``tprl train --config tuned``)
CONFIGS_DIR: Path = _directory("configs")
