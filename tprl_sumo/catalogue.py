"""The rule catalogue: traffic rules with ids, formulas, parameters and sources, shipped as package data.

Scenario files pull a rule by id (``[[rules]] use = "keep_right_grace"``, optionally overriding its
parameters); `tprl rules list` and `tprl rules explain ID` show it. The catalogue is one TOML file,
``tprl_sumo/data/rules/catalogue.toml``, read through importlib.resources; a formula's ``{name}`` placeholders are
filled with the rule's parameters (numbers, seconds for time bounds). Documentation: docs/rules.md, "The rule
catalogue".
"""

from __future__ import annotations

import math
import string
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from tprl_sumo.data import RULES_DIR
from tprl_sumo.ltl import KNOWN_ATOMS, Formula, FormulaError, atoms, parse

__all__ = ["CatalogueRule", "CATALOGUE_FILE", "catalogue", "catalogue_rule", "CatalogueError"]

#: the shipped catalogue
CATALOGUE_FILE: Path = RULES_DIR / "catalogue.toml"


class CatalogueError(ValueError):
    """A rule id or parameter the catalogue does not have, or a parameter value that makes no formula.

    ``field`` names what is wrong relative to the scenario's rule entry (``use``, ``params.grace``).
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class CatalogueRule:
    """One catalogue entry: the formula template, its default parameters and where the rule comes from."""

    id: str
    template: str  #: the formula text with ``{name}`` placeholders
    summary: str
    source: str
    scale: float  #: robustness that earns the full weight in the ``robustness`` preset [unit]
    unit: str  #: the unit of the rule's robustness
    parameters: Mapping[str, float] = field(default_factory=dict)  #: defaults (seconds for time bounds)
    parameter_docs: Mapping[str, str] = field(default_factory=dict)

    def formula_text(self, overrides: Mapping[str, object] | None = None) -> str:
        """The formula with the parameters filled in (defaults, then ``overrides``).

        Raises `CatalogueError` for an unknown parameter or a value that is not a finite number >= 0.
        """
        values = dict(self.parameters)
        for name, value in (overrides or {}).items():
            if name not in self.parameters:
                known = ", ".join(sorted(self.parameters)) or "none"
                raise CatalogueError(
                    f"params.{name}", f"unknown parameter of rule {self.id!r} (its parameters: {known})"
                )
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise CatalogueError(f"params.{name}", f"must be a finite number >= 0 (got {value!r})")
            values[name] = float(value)
        return self.template.format(**{k: _number(v) for k, v in values.items()})

    def formula(self, overrides: Mapping[str, object] | None = None) -> Formula:
        """The parsed formula (atoms checked against ``KNOWN_ATOMS``); `CatalogueError` on a bad parameter."""
        text = self.formula_text(overrides)
        try:
            return parse(text, known_atoms=KNOWN_ATOMS)
        except FormulaError as exc:
            where = "params" if overrides else "formula"
            raise CatalogueError(where, f"rule {self.id!r} gives {text!r}: {exc}") from None

    @property
    def labels(self) -> tuple[str, ...]:
        """The atoms (labels) the rule reads, sorted."""
        return tuple(sorted(atoms(self.formula())))


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


@lru_cache(maxsize=4)
def _load(path: str) -> dict[str, CatalogueRule]:
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    rules: dict[str, CatalogueRule] = {}
    for rid, entry in raw.get("rules", {}).items():
        params = {k: float(v) for k, v in entry.get("parameters", {}).items()}
        placeholders = {name for _, name, _, _ in string.Formatter().parse(entry["formula"]) if name}
        if placeholders != set(params):
            raise RuntimeError(
                f"catalogue rule {rid!r}: placeholders {sorted(placeholders)} != parameters {sorted(params)}"
            )
        rule = CatalogueRule(
            id=rid, template=entry["formula"], summary=entry["summary"], source=entry["source"],
            scale=float(entry["scale"]), unit=entry["unit"], parameters=params,
            parameter_docs=dict(entry.get("parameter_docs", {})),
        )
        rule.formula()  # a broken catalogue fails at load, not in a scenario
        rules[rid] = rule
    return rules


def catalogue(path: str | Path | None = None) -> dict[str, CatalogueRule]:
    """Every catalogue rule by id, in the file's order (default: the shipped catalogue)."""
    return dict(_load(str(path if path is not None else CATALOGUE_FILE)))


def catalogue_rule(rule_id: str) -> CatalogueRule:
    """The shipped catalogue's rule ``rule_id``; `CatalogueError` (field ``use``) listing the ids otherwise."""
    rules = _load(str(CATALOGUE_FILE))
    if rule_id not in rules:
        raise CatalogueError("use", f"unknown rule id {rule_id!r} (catalogue ids: {', '.join(rules)})")
    return rules[rule_id]
