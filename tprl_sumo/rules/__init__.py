"""Traffic rules in LTL over finite traces: parse rule texts, evaluate them offline, monitor them online.

>>> from tprl_sumo.rules import parse, holds, RuleMonitor
>>> r1 = parse("G(!dense -> rightmost_lane)", known_atoms=KNOWN_ATOMS)
>>> holds(r1, [{"dense": False, "rightmost_lane": True}, {"dense": True, "rightmost_lane": False}])
True
>>> RuleMonitor(r1, "R1").step({"dense": False, "rightmost_lane": False})
<Verdict.VIOLATED: 'violated'>

The formula language itself is the leaf module `tprl_sumo.ltl` (scenario validation uses it too); it is
re-exported here whole. Grammar, semantics and the monitor's verdict rules: docs/rules.md.
"""

from tprl_sumo import ltl
from tprl_sumo.lazy import lazy_exports
from tprl_sumo.ltl import *  # noqa: F403 - the formula language, re-exported whole (its names: ltl.__all__)
from tprl_sumo.rules.monitor import PAPER_RULES, RuleMonitor, Verdict

__all__ = [
    *ltl.__all__,
    "PAPER_RULES",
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

__getattr__ = lazy_exports(__name__, {
    "Labeler": "labels", "LabelDetail": "labels", "compute_labels": "labels", "safe_distance": "labels",
    "RuleBook": "reward", "StepRewards": "reward", "ViolationEvent": "reward",
})
