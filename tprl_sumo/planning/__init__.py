"""Low-level ego driving: vehicle model, hybrid A* planner, MPC tracker, emergency brake, the ego driver with its
command interface, and the hand-written high-level policies.

`PlannerDriver` (driver.py) is what a World's ego uses; `Command` / `Refusal` (commands.py) are the vocabulary
between a policy and it; `RulePolicy` / `KeepPolicy` (policies.py) the baselines. Loaded on first use.
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["Command", "Refusal", "N_COMMANDS", "PlannerDriver", "DriverConfig", "HybridAStar", "PlannerConfig",
           "MPCTracker", "MPCConfig", "EmergencyBrake", "VehicleParams", "RulePolicy", "KeepPolicy"]

__getattr__ = lazy_exports(__name__, {
    "Command": "commands", "Refusal": "commands", "N_COMMANDS": "commands",
    "PlannerDriver": "driver", "DriverConfig": "driver",
    "HybridAStar": "hybrid_astar", "PlannerConfig": "hybrid_astar",
    "MPCTracker": "mpc", "MPCConfig": "mpc",
    "EmergencyBrake": "safety", "VehicleParams": "vehicle",
    "RulePolicy": "policies", "KeepPolicy": "policies",
})
