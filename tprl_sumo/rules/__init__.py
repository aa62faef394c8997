"""Traffic rules in LTL over finite traces: parse rule texts, evaluate them offline, monitor them online.

>>> from tprl_sumo.rules import parse, holds, RuleMonitor
>>> r1 = parse("G(!dense -> rightmost_lane)", known_atoms=KNOWN_ATOMS)
>>> holds(r1, [{"dense": False, "rightmost_lane": True}, {"dense": True, "rightmost_lane": False}])
True
>>> RuleMonitor(r1, "R1").step({"dense": False, "rightmost_lane": False})
<Verdict.VIOLATED: 'violated'>

Grammar, semantics and the monitor's verdict rules: docs/rules.md.
"""

from tprl_sumo.ltl import (
    FALSE,
    KNOWN_ATOMS,
    MAX_NESTING,
    TRUE,
    And,
    Atom,
    Const,
    Finally,
    Formula,
    FormulaError,
    Globally,
    Iff,
    Implies,
    MissingAtomError,
    Next,
    Not,
    Or,
    Until,
    atoms,
    has_future_operators,
    holds,
    is_propositional,
    parse,
    truth_values,
)

from .monitor import PAPER_RULES, RuleMonitor, Verdict

__all__ = [
    "KNOWN_ATOMS",
    "MAX_NESTING",
    "PAPER_RULES",
    "Formula",
    "Atom",
    "Const",
    "TRUE",
    "FALSE",
    "Not",
    "And",
    "Or",
    "Implies",
    "Iff",
    "Next",
    "Globally",
    "Finally",
    "Until",
    "FormulaError",
    "MissingAtomError",
    "parse",
    "holds",
    "truth_values",
    "atoms",
    "has_future_operators",
    "is_propositional",
    "Verdict",
    "RuleMonitor",
    # labels and rewards (loaded on first use: they depend on the simulation layer, the formula layer does not)
    "Labeler",
    "LabelDetail",
    "compute_labels",
    "safe_distance",
    "RuleBook",
    "StepRewards",
    "ViolationEvent",
]

_LAZY = {
    "Labeler": "labels",
    "LabelDetail": "labels",
    "compute_labels": "labels",
    "safe_distance": "labels",
    "RuleBook": "reward",
    "StepRewards": "reward",
    "ViolationEvent": "reward",
}


def __getattr__(name: str):
    """Lazy exports of `labels` and `reward` (`tprl_sumo.rules.RuleBook` etc.)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
