"""The multi-agent core: a PettingZoo ParallelEnv over the SUMO world, one agent per ego.

Every ego of the scenario is an agent; SUMO targets are traffic. An agent's action (0 stay, 1 left, 2 right)
goes to its ego driver's command interface; the reward comes from the scenario's LTL rules (plus the progress
term of the `progress` preset). How often an agent acts, and what one sample is, is the time-period variant:

- `no-skip`:     one env step = one simulation step; a command every step (refused while a trajectory executes).
- `period-skip`: one env step = one simulation step; the command is sent only every N steps (the actions of the
  other steps are ignored), every per-step sample is kept.
- `tprl`:        one env step = N simulation steps; the action is held; reward = sum_n gamma^n r_n.
- `tprl-mean`:   as tprl, reward = mean_n r_n.

Agents and time (for TorchRL's PettingZooWrapper): every agent exists from `reset` on. `reset` advances the
simulation until the first ego has departed (so a target's head start happens inside reset); an ego that
departs later is present but inactive (`infos[a]["active"] = False`, zero observation and reward, its action
ignored) until it does. An agent whose laps are done is terminated and leaves `agents` (PettingZoo semantics;
wrap with `use_mask=True`). At `max_time` every remaining agent is truncated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.envs.variants import VARIANTS, sim_steps_per_env_step
from tprl_sumo.errors import UserError
from tprl_sumo.planning.commands import N_COMMANDS, REFUSAL_CODES
from tprl_sumo.planning.driver import DriverConfig, PlannerDriver
from tprl_sumo.planning.hybrid_astar import PlannerConfig
from tprl_sumo.planning.mpc import MPCConfig
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.planning.safety import EmergencyBrakeConfig
from tprl_sumo.randomize import draw_episode
from tprl_sumo.rules.reward import RuleBook
from tprl_sumo.scaling import Scale, scaling_table
from tprl_sumo.scenario import LabelParams, Scenario, VehicleSpec
from tprl_sumo.sim.observation import nearest_vehicles, paper_observation
from tprl_sumo.sim.world import SumoDriver, World

__all__ = ["TPRLParallelEnv", "AgentStep", "VARIANTS", "EnvConfig", "make_parallel_env", "observation_size",
           "SCALED_SETTINGS", "scaling_reference", "ego_sensing_range", "observation_si", "observation_scales"]

OBSERVATIONS = ("paper", "extended")


@dataclass(frozen=True)
class EnvConfig:
    """What the env exposes; scenario-level settings (N, rules, reward preset) come from the scenario."""

    variant: str = "tprl"
    gamma: float = 0.99  # discount inside a period (tprl)
    observation: str = "paper"  # paper = {r_s, r_d, d_l, d_r, v}; extended = + K nearest vehicles
    k_nearest: int = 2  # vehicles in the extended observation
    sensing_range: float = 10.0  # [m] r_s is clipped to +-this; no vehicle in range -> r_s = +range; a model-car
                                 # value scaled to each ego as a distance driven (x desired speed / 0.556 m/s)
    randomize: bool = False  # draw each episode from the scenario's [randomize] table (tprl_sumo.randomize),
                             # seeded from the env's reset seed; the scenario must have one
    max_time: float | None = None  # [s] override of the scenario's episode max_time
    record_step_rewards: bool = False  # keep every simulation step's reward per agent in `env.step_rewards`
    sumo_backend: str = "libsumo"  # or "traci" (slower; several simulations in one process)
    ego_driver: str = "planner"  # planner = hybrid A* + MPC + brake (actions are commands); sumo = SUMO drives
                                 # the egos (actions are ignored: a baseline for evaluation)
    rule_robustness: bool = False  # compute every rule's robustness each step (StepRewards.robustness; evaluation)

    #: sensing_range is scaled to each ego (`TPRLParallelEnv.sensing_range`); the rest is not a length
    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {"sensing_range": "travel"}
    UNSCALED: ClassVar[tuple[str, ...]] = ("variant", "gamma", "observation", "k_nearest", "randomize", "max_time",
                                           "record_step_rewards", "sumo_backend", "ego_driver", "rule_robustness")

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise UserError(f"variant: must be one of {', '.join(VARIANTS)} (got {self.variant!r})")
        if self.observation not in OBSERVATIONS:
            raise UserError(f"observation: must be one of {', '.join(OBSERVATIONS)} (got {self.observation!r})")
        if self.ego_driver not in ("planner", "sumo"):
            raise UserError(f"ego_driver: must be planner or sumo (got {self.ego_driver!r})")
        if not 0.0 < self.gamma <= 1.0:
            raise UserError(f"gamma: must be in (0, 1] (got {self.gamma!r})")


def observation_size(config: EnvConfig) -> int:
    return 5 + (3 * config.k_nearest if config.observation == "extended" else 0)


def ego_sensing_range(config: EnvConfig, spec: VehicleSpec, lane_width: float) -> float:
    """An ego's sensing range [m]: `config.sensing_range` (a model-car value) scaled to the vehicle `spec` in
    lanes `lane_width` [m] wide (tprl_sumo.scaling, `EnvConfig.SCALING`)."""
    return Scale.of(spec.length, lane_width, spec.desired_speed).apply("travel", config.sensing_range)


def observation_si(world: Any, vid: str, config: EnvConfig, sensing_range: float) -> np.ndarray:
    """The unscaled observation of ego `vid` in `world` (a World or the decision server's FrameWorld) [SI units;
    see tprl_sumo.sim.observation]; `sensing_range` [m] from `ego_sensing_range`."""
    near = nearest_vehicles(world, vid, sensing_range)
    paper = paper_observation(world, vid, sensing_range, near=near).astype(np.float64)
    if config.observation != "extended":
        return paper  # (the paper observation, every step of no-skip: no list round trip)
    vec = list(paper)
    for k in range(config.k_nearest):
        vec += list(near[k]) if k < len(near) else [sensing_range, 0.0, 0.0]
    return np.asarray(vec, dtype=np.float64)


def observation_scales(config: EnvConfig, spec: VehicleSpec, lane_width: float) -> np.ndarray:
    """The divisors that make an ego's SI observation the policy's scale-free one (float64, one per value):
    r_s / sensing range, r_d, d_l, d_r / lane width, v / desired speed (extended: per nearest vehicle r_s, r_d,
    relative speed the same way). The env divides by these; `tprl export` folds them into the exported graph."""
    r = ego_sensing_range(config, spec, lane_width)
    w = lane_width
    base = [r, w, w, w, spec.desired_speed]
    if config.observation == "extended":
        base += [r, w, spec.desired_speed] * config.k_nearest
    return np.asarray(base, dtype=np.float64)


class AgentStep(NamedTuple):
    """One agent's values after an env step (`TPRLParallelEnv.step_agent`): its infos' numbers without the dict."""

    observation: np.ndarray  # float32, scaled (the step's observation)
    rule_reward: list[float]  # this step's sum per rule, in `rule_names` order
    progress: float  # [m]
    emergency_brakes: int
    refused: bool
    sim_steps: int
    reward: float
    terminated: bool
    truncated: bool


class _StepOutcome(NamedTuple):
    """What an env step did, before the observations (`TPRLParallelEnv._step_core`): the agents it stepped,
    their command results and simulation step counts, rewards, terminations and truncations."""

    agents: list[str]
    results: dict[str, Any]
    counts: dict[str, int]
    rewards: dict[str, float]
    terminations: dict[str, bool]
    truncations: dict[str, bool]


class TPRLParallelEnv(ParallelEnv):
    """PettingZoo ParallelEnv of a scenario; see the module docstring for variants and agent timing.

    Observations are scaled to about [-1, 1]: r_s / sensing_range, r_d / lane_width, d_l / lane_width,
    d_r / lane_width, v / desired_speed (the extended part: per nearest vehicle r_s, r_d, relative speed, scaled
    the same way). The unscaled vector is in `infos[agent]["obs_si"]`.
    """

    metadata = {"name": "tprl_sumo_v0", "render_modes": []}

    def __init__(self, scenario: Scenario, config: EnvConfig | None = None,
                 driver_config: DriverConfig | None = None, fcd_file: str | None = None) -> None:
        self.scenario = scenario
        self.fcd_file = fcd_file
        #: callables(world) after every simulation step (recorders); kept across resets
        self.listeners: list = []
        #: callables(env, step_rewards) after every simulation step, with the rule book's per-ego StepRewards
        self.step_hooks: list = []
        self.config = config or EnvConfig()
        self.driver_config = driver_config
        self.possible_agents = [v.id for v in scenario.egos]
        self.rule_names = [r.name for r in scenario.rules]
        self.last_reason: dict[str, str] = {}
        self.commands_this_step: dict[str, tuple] = {}
        self._si_cache: dict[str, tuple[int, np.ndarray]] = {}
        self._obs_scales: dict[str, np.ndarray] = {}  # per agent: observation_scales of its vehicle
        self.agents: list[str] = []
        self.period = scenario.decision_period
        self._world: World | None = None
        self._drivers: dict[str, PlannerDriver] = {}
        self._book: RuleBook | None = None
        self._rng = np.random.default_rng(scenario.seed)
        self._episode = 0
        if self.config.randomize and not scenario.randomize.active:
            raise UserError(f"scenario {scenario.name!r}: randomize (env.randomize) needs a [randomize] table in "
                            "the scenario file (docs/scenarios.md, 'Randomised episodes')")
        self._sim_steps = 0
        n = observation_size(self.config)
        self._obs_space = spaces.Box(low=-np.inf, high=np.inf, shape=(n,), dtype=np.float32)
        self._act_space = spaces.Discrete(N_COMMANDS)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    # --------------------------------------------------------------------------------------------- episode
    def _episode_scenario(self, seed: int) -> Scenario:
        """This episode's scenario: the file's, or (env.randomize) a draw from its `[randomize]` table."""
        sc = self.scenario
        if self.config.max_time is not None:
            sc = replace(sc, episode=replace(sc.episode, max_time=self.config.max_time))
        if not self.config.randomize:
            return sc
        return draw_episode(sc, seed, 0)[0]  # a function of the reset seed alone

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        sumo_seed = int(self._rng.integers(0, 2**31 - 1))
        sc = self._episode_scenario(sumo_seed)
        if self._world is not None and self._world.scenario != sc:
            self._world.close()
            self._world = None
        if self._world is None:
            self._drivers = {}
            self._world = World(sc, {vid: self._make_driver(vid) for vid in self.possible_agents},
                                backend=self.config.sumo_backend, fcd_file=self.fcd_file)
        else:
            for vid in self.possible_agents:
                self._world.drivers[vid] = self._make_driver(vid)
        self._drivers = dict(self._world.drivers)  # type: ignore[arg-type]
        self._obs_scales = {}
        self._world.reset(sumo_seed)
        self._book = RuleBook.from_scenario(sc, robustness=self.config.rule_robustness)
        self._book.reset()
        self._world.listeners[:] = list(self.listeners)
        self._episode += 1
        self._sim_steps = 0
        self._acc = {a: _Acc() for a in self.possible_agents}
        self.step_rewards: dict[str, list[float]] = {a: [] for a in self.possible_agents}
        world = self._world
        while not any(world.states[a].present for a in self.possible_agents):
            self._advance()
            if world.episode_over():
                raise UserError(f"scenario {sc.name!r}: no ego departed before the episode ended")
        self.agents = list(self.possible_agents)
        self._env_steps = 0  # period-skip sends a command at env steps 0, N, 2N, ... of the episode
        obs = {a: self._observe(a) for a in self.agents}
        infos = {a: self._info(a, None) for a in self.agents}
        return obs, infos

    def _make_driver(self, vid: str):
        if self.config.ego_driver == "sumo":
            return SumoDriver()
        return PlannerDriver(self.driver_config)

    def _advance(self) -> dict[str, float]:
        """One simulation step; returns the per-step reward of each ego (rules + progress)."""
        assert self._world is not None and self._book is not None
        world = self._world
        drivers = self._drivers
        agents = self.possible_agents
        eb_before = [_brakes(drivers[a]) for a in agents]
        world.step()
        self._sim_steps += 1
        step_rewards = self._book.step(world)
        for hook in self.step_hooks:
            hook(self, step_rewards)
        self.commands_this_step = {}
        record = self.config.record_step_rewards
        out = {}
        for a, eb in zip(agents, eb_before):
            sr = step_rewards.get(a)
            if sr is None:
                out[a] = 0.0
                continue
            out[a] = sr.total
            if record:
                self.step_rewards[a].append(sr.total)
            acc = self._acc[a]
            acc.add_rules(sr.per_rule, sr.progress)
            acc.period_brakes += _brakes(drivers[a]) - eb
        return out

    def step(self, actions: dict[str, int]):
        """PettingZoo's step: per agent the observation, reward, termination, truncation and info dicts."""
        out = self._step_core(actions)
        obs = {a: self._observe(a) for a in out.agents}
        infos = {a: self._info(a, out.results.get(a)) for a in out.agents}
        for a in out.agents:
            infos[a]["sim_steps"] = out.counts[a]
        self._retire(out)
        return obs, out.rewards, out.terminations, out.truncations, infos

    def step_agent(self, agent: str, action: int) -> AgentStep:
        """`step({agent: action})` (any other agent stays) returning only `agent`'s values the TorchRL env reads,
        without the dicts: the single-agent env's path (no-skip steps 20000 times an epoch). The same side
        effects as `step` (`last_reason`, the observation cache)."""
        out = self._step_core({agent: action})
        if agent not in out.agents:
            raise KeyError(f"step_agent: {agent!r} is not an active agent (done: call reset() first)")
        _, accepted, _ = self._command_fields(agent, out.results.get(agent))
        acc = self._acc[agent]
        row = AgentStep(self._observe(agent), [acc.period_rules.get(n, 0.0) for n in self.rule_names],
                        acc.period_progress, acc.period_brakes, accepted is False, out.counts[agent],
                        out.rewards[agent], out.terminations[agent], out.truncations[agent])
        self._retire(out)
        return row

    def _step_core(self, actions: dict[str, int]) -> _StepOutcome:
        """Send the commands, advance the simulation by one env step of the variant, sum the rewards."""
        assert self._world is not None, "call reset() first"
        world = self._world
        cfg = self.config
        variant = cfg.variant
        agents = self.agents
        states = world.states
        done_laps = self._done_laps_of(states)
        results: dict[str, Any] = {}
        self.commands_this_step = results  # read by step hooks during the first simulation step of this env step
        for a in agents:
            acc = self._acc[a]
            acc.begin()
            if not states[a].present or done_laps(a):
                continue
            act = int(actions.get(a, 0))
            send = variant != "period-skip" or self._env_steps % self.period == 0
            if send and act and isinstance(self._drivers[a], PlannerDriver):
                res = self._drivers[a].command(act)
                results[a] = (act, res.accepted, res.reason)
            else:
                results[a] = (act, None, "not sent" if not send else "stay")
        self._env_steps += 1
        n_steps = sim_steps_per_env_step(variant, self.period)
        totals = {a: 0.0 for a in agents}
        counts = {a: 0 for a in agents}
        tprl, gamma = variant == "tprl", cfg.gamma
        for _ in range(n_steps):
            active = [a for a in agents if states[a].present and not done_laps(a)]
            r = self._advance()
            for a in active:
                weight = gamma ** counts[a] if tprl else 1.0
                totals[a] += weight * r[a]
                counts[a] += 1
            if world.episode_over() or any(done_laps(a) for a in agents):
                break
        rewards = {}
        for a in agents:
            if variant == "tprl-mean" and counts[a]:
                rewards[a] = totals[a] / counts[a]
            else:
                rewards[a] = totals[a]
        over = world.episode_over()
        truncated_all = over and not world.egos_done()
        terminations = {a: done_laps(a) for a in agents}
        truncations = {a: bool(truncated_all and not terminations[a]) for a in agents}
        return _StepOutcome(list(agents), results, counts, rewards, terminations, truncations)

    def _retire(self, out: _StepOutcome) -> None:
        """Agents terminated or truncated in the step `out` leave `agents`; the last one ends the rule book."""
        self.agents = [a for a in out.agents if not (out.terminations[a] or out.truncations[a])]
        if not self.agents and self._book is not None:
            self._book.finish()

    def _done_laps(self, a: str) -> bool:
        return self._done_laps_of(self._world.states)(a)  # type: ignore[union-attr]

    def _done_laps_of(self, states: dict[str, Any]) -> Callable[[str], bool]:
        """`_done_laps` over `states` with the lap target looked up once (the env step asks per simulation step)."""
        laps = self.scenario.episode.ego_laps
        if laps is None:
            return lambda a: False

        def done(a: str) -> bool:
            st = states[a]
            return st.departed_at is not None and st.laps >= laps

        return done

    # ---------------------------------------------------------------------------------------- observation
    def _observe(self, a: str) -> np.ndarray:
        world = self._world
        assert world is not None
        st = world.states[a]
        n = observation_size(self.config)
        if not st.present:
            return np.zeros(n, dtype=np.float32)
        vec = self.observe_si(a)
        self._si_cache[a] = (world.session.step_count, vec)
        return (vec / self._scales(a)).astype(np.float32)

    def sensing_range(self, a: str) -> float:
        """Agent `a`'s sensing range [m]: `EnvConfig.sensing_range` scaled to its vehicle (tprl_sumo.scaling), so
        the scaled observation means the same at 20 m/s as on the 0.556 m/s model car."""
        return float(self._scales(a)[0])  # (r_s's divisor)

    def _scales(self, a: str) -> np.ndarray:
        hit = self._obs_scales.get(a)
        if hit is None:
            st = self._world.states[a]  # type: ignore[union-attr]
            hit = self._obs_scales[a] = observation_scales(self.config, st.spec, st.geometry.lane_width)
        return hit

    def _cached_si(self, a: str) -> np.ndarray:
        """The unscaled observation computed for this step's obs (zeros for an absent vehicle)."""
        world = self._world
        assert world is not None
        hit = self._si_cache.get(a)
        if not world.states[a].present:
            return np.zeros(observation_size(self.config), dtype=np.float32)
        if hit is None or hit[0] != world.session.step_count:
            return self.observe_si(a).astype(np.float32)
        return hit[1].astype(np.float32)

    def observe_si(self, a: str) -> np.ndarray:
        """The unscaled observation of agent `a` (SI units; see tprl_sumo.sim.observation)."""
        assert self._world is not None
        return observation_si(self._world, a, self.config, self.sensing_range(a))

    def _info(self, a: str, result) -> dict[str, Any]:
        """Numeric infos only (TorchRL's PettingZooWrapper turns them into tensors); the same keys every step.

        rule_reward: this step's reward per rule, in `self.rule_names` order; refusal: REFUSAL_CODES code (0 = none);
        the human-readable reason of the last command is in `self.last_reason[agent]`.
        """
        world = self._world
        assert world is not None
        st = world.states[a]
        acc = self._acc[a]
        drv = self._drivers[a]
        command, accepted, code = self._command_fields(a, result)
        return {
            "active": bool(st.present and not self._done_laps(a)),
            "laps": int(st.laps),
            "lane": int(st.lane),
            "time": float(world.time),
            "rule_reward": np.array([acc.period_rules.get(n, 0.0) for n in self.rule_names], dtype=np.float32),
            "progress": float(acc.period_progress),
            "emergency_brakes": int(acc.period_brakes),
            "executing": bool(getattr(drv, "world", None) is not None and drv.executing),
            "obs_si": self._cached_si(a),
            "command": int(command),
            "refused": accepted is False,
            "refusal": int(code),
            "sim_steps": 0,
        }

    def _command_fields(self, a: str, result: tuple | None) -> tuple[int, bool | None, int]:
        """(command, accepted, refusal code) of agent `a`'s command `result` of this step; its reason becomes
        `last_reason[a]`."""
        command, accepted, reason = result if result is not None else (0, None, "")
        self.last_reason[a] = reason
        code = 0 if accepted is not False else REFUSAL_CODES.get(reason, len(REFUSAL_CODES) + 1)
        return command, accepted, code

    # ---------------------------------------------------------------------------------------------- access
    @property
    def world(self) -> World | None:
        return self._world

    @property
    def rule_book(self) -> RuleBook | None:
        return self._book

    def driver(self, agent: str) -> PlannerDriver:
        return self._drivers[agent]

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def render(self) -> None:
        return None

    def state(self) -> np.ndarray:
        return np.concatenate([self._observe(a) for a in self.possible_agents])


def _brakes(driver) -> int:
    brake = getattr(driver, "brake", None)
    return brake.activations if brake is not None else 0


class _Acc:
    """Per-agent accumulators of one env step (a period for tprl)."""

    def __init__(self) -> None:
        self.period_rules: dict[str, float] = {}
        self.period_progress = 0.0
        self.period_brakes = 0

    def begin(self) -> None:
        self.period_rules = {}
        self.period_progress = 0.0
        self.period_brakes = 0

    def add_rules(self, per_rule: dict[str, float], progress: float) -> None:
        for k, v in per_rule.items():
            self.period_rules[k] = self.period_rules.get(k, 0.0) + v
        self.period_progress += progress


def make_parallel_env(scenario_path: str | Path | Scenario, **overrides: Any) -> TPRLParallelEnv:
    """The PettingZoo env of a scenario file; overrides are EnvConfig fields (variant=..., gamma=...) or
    scenario fields (seed=..., decision_period=...)."""
    sc = scenario_path if isinstance(scenario_path, Scenario) else scenario_mod.load(scenario_path)
    env_fields = set(EnvConfig.__dataclass_fields__)
    sc_fields = set(Scenario.__dataclass_fields__)
    env_kw = {k: v for k, v in overrides.items() if k in env_fields}
    sc_kw = {k: v for k, v in overrides.items() if k in sc_fields and k not in env_fields}
    unknown = set(overrides) - env_fields - sc_fields
    if unknown:
        raise UserError(f"make_parallel_env: unknown overrides {sorted(unknown)}; "
                        f"env: {sorted(env_fields)}, scenario: {sorted(sc_fields)}")
    if sc_kw:
        sc = replace(sc, **sc_kw)
    return TPRLParallelEnv(sc, EnvConfig(**env_kw))


#: every settings class whose lengths, speeds and tolerances follow the vehicle and net (tprl_sumo.scaling)
SCALED_SETTINGS: tuple[type, ...] = (EnvConfig, DriverConfig, PlannerConfig, MPCConfig, EmergencyBrakeConfig,
                                     RulePolicy, LabelParams)


def scaling_reference() -> str:
    """The table of docs/scenarios.md ("Scale"): every scaled setting, its model-car value and its rule."""
    return scaling_table(*SCALED_SETTINGS)
