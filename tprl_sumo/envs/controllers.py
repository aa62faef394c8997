"""Who picks an agent's action in a recorded episode: the hand-written baselines here, learned policies in
`agents.policy.PolicyController`. A controller also says how the env must be built for it."""

from __future__ import annotations

from typing import Any

from tprl_sumo.envs.core import TPRLParallelEnv
from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import Command
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import KeepPolicy, RulePolicy

__all__ = ["Controller", "BaselineController", "BASELINES"]

#: rule = the paper's rule-based reference; keep = never change lanes; sumo = SUMO's own driver models
BASELINES = ("rule", "keep", "sumo")


class Controller:
    """Chooses each agent's action; `variant`, `observation`, `k_nearest`, `ego_driver` say how the env must be
    built for it; `name` and `info` describe it in eval.json."""

    variant = "no-skip"
    observation = "paper"
    k_nearest = 2
    ego_driver = "planner"
    name = ""
    info: dict[str, Any] = {}

    def act(self, env: TPRLParallelEnv, agent: str, obs: Any) -> int:
        """The action of `agent` now (0 stay, 1 left, 2 right)."""
        return int(Command.STAY)


class BaselineController(Controller):
    """A hand-written baseline (`BASELINES`) acting every simulation step."""

    def __init__(self, name: str) -> None:
        if name not in BASELINES:
            raise UserError(f"baseline {name!r}: must be one of {', '.join(BASELINES)}")
        self.name = name
        self.policy: RulePolicy | KeepPolicy | None = (RulePolicy() if name == "rule" else KeepPolicy()
                                                       if name == "keep" else None)
        if name == "sumo":
            self.ego_driver = "sumo"
        self.info = {"kind": "baseline", "policy": name}

    def act(self, env: TPRLParallelEnv, agent: str, obs: Any) -> int:
        if self.policy is None:
            return int(Command.STAY)
        drv = env.driver(agent)
        world = env.world
        if not isinstance(drv, PlannerDriver) or drv.world is None or world is None:
            return int(Command.STAY)
        return int(self.policy.act(world, agent, drv))
