"""Evaluation: test metrics of frozen policies on the crossroad, reports and figures, the paper's comparison.

`evaluate(policy, scenario, out)` (`tprl evaluate`), `report(dirs, out)` (`tprl report`),
`reproduce(budget, out)` (`tprl reproduce`), `soak(scenario, out, episodes, seed)` (`tprl soak`),
`sweep(base_config, study_dir, trials)` (`tprl sweep`). Loaded on first use.
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["evaluate", "make_controller", "report", "reproduce", "BUDGETS", "soak", "check_fcd",
           "sweep"]

__getattr__ = lazy_exports(__name__, {
    "evaluate": "evaluate", "make_controller": "evaluate", "report": "report", "reproduce": "reproduce",
    "BUDGETS": "reproduce", "soak": "soak", "check_fcd": "fcd_check",
    "sweep": "sweep",
})
