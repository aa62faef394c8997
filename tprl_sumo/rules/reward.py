"""Rule rewards, compliance and violation events for the egos of a world: labels -> monitors -> reward terms.

`RuleBook` holds one `Labeler` and one `RuleMonitor` per rule for every ego. Each simulation step,
``step(world)`` computes the labels of every present ego, steps its monitors and returns its `StepRewards`:

* ``per_rule[name] = -weight`` when the rule's monitor reports a violation at this step, else 0;
* ``progress = progress_weight * (metres of route progress this step)`` with the ``progress`` preset, 0 with
  ``paper``;
* ``total = sum(per_rule) + progress``. With the paper's two rules at weight 1 and preset ``paper``,
  ``total = R1 + R2 in {-2, -1, 0}``.
* preset ``robustness``: ``per_rule[name] = weight * clip(robustness / scale, -1, 1)`` for every rule whose
  monitor gives a robustness (``G(f)`` with f propositional, past-time or bounded), the paper's ``-weight`` per
  violation for the others; ``progress`` as above when ``progress_weight`` > 0.

With ``robustness=True`` (always with that preset) each `StepRewards` also carries every rule's robustness,
clipped to +-relation_range like the labels' (NaN where there is none yet: the first ``delay`` steps of a
future-bounded rule, or an unbounded rule).

``finish()`` ends the episode (resolves rules that are still undecided, LTLf semantics), ``compliance()`` gives
the fraction of steps each rule holds, ``events()`` the violations with their step and time. Why a progress term
exists, and its scale, is explained in docs/rules.md, "Rewards and compliance".
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from tprl_sumo.ltl import KNOWN_ATOMS
from tprl_sumo.scenario import REWARD_PRESETS, LabelParams, RewardSpec, RuleSpec, Scenario

from .labels import Labeler
from .monitor import RuleMonitor, Verdict

__all__ = ["RuleBook", "StepRewards", "ViolationEvent"]

_VIOLATED = Verdict.VIOLATED


@dataclass(slots=True)
class StepRewards:
    """One ego's reward terms for one simulation step."""

    total: float  #: sum of ``per_rule`` values and ``progress``
    per_rule: dict[str, float]  #: rule name -> -weight if violated at this step, else 0.0
    progress: float  #: progress reward term (progress_weight * progress_m; 0 with the paper preset)
    progress_m: float  #: [m] route progress of the ego during this step
    labels: dict[str, bool]  #: the atomic propositions at this step
    violated: tuple[str, ...]  #: names of the rules violated at this step (in rule order)
    #: rule name -> robustness of the position judged at this step (books with robustness=True only)
    robustness: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ViolationEvent:
    """A counted violation of one rule by one ego."""

    ego: str
    rule: str
    step: int  #: simulation step of the state that violated it (time / step_length, 1 = state after step 1)
    time: float  #: [s] simulation time of that state
    ego_step: int  #: index of that step in the ego's own trace (0 = its first labelled step)
    at_finish: bool = False  #: counted by finish() (an obligation the episode ended without meeting)


class RuleBook:
    """Rules, labels and reward terms of every ego of a scenario.

    Args:
        rules: the traffic rules (name, LTL formula text, weight); formulas are parsed with ``KNOWN_ATOMS``.
        egos: the ego vehicle ids to monitor.
        labels: label parameters.
        reward: reward preset (``paper``: rules only; ``progress``: rules + ``progress_weight`` per metre;
            ``robustness``: clipped robustness per rule).
        net_file: the SUMO net (default: taken from ``world.scenario`` at the first step).
        step_length: simulation step [s]; needed by rules with time bounds.
        robustness: compute every rule's robustness each step (for evaluation; implied by preset robustness).

    Usage per episode: ``reset()``, then ``step(world)`` after every ``world.step()``, then ``finish()``.
    Egos that are not present (not departed yet, or arrived) are skipped: no labels, no rule steps, no entry in
    the returned dict. Compliance and events therefore count the ego's own steps only.
    """

    def __init__(
        self,
        rules: Iterable[RuleSpec],
        egos: Sequence[str],
        labels: LabelParams | None = None,
        reward: RewardSpec | None = None,
        *,
        net_file: str | None = None,
        step_length: float | None = None,
        robustness: bool = False,
    ) -> None:
        self.rules: tuple[RuleSpec, ...] = tuple(rules)
        self.egos: tuple[str, ...] = tuple(egos)
        self.label_params = labels if labels is not None else LabelParams()
        self.reward_spec = reward if reward is not None else RewardSpec()
        names = [r.name for r in self.rules]
        if len(set(names)) != len(names):
            raise ValueError(f"rule names must be unique (got {names!r})")
        if len(set(self.egos)) != len(self.egos):
            raise ValueError(f"ego ids must be unique (got {list(self.egos)!r})")
        rs = self.reward_spec
        if rs.preset not in REWARD_PRESETS:
            raise ValueError(f"reward preset must be one of {', '.join(REWARD_PRESETS)} (got {rs.preset!r})")
        if not (math.isfinite(rs.progress_weight) and rs.progress_weight >= 0.0):
            raise ValueError(f"progress_weight must be a finite number >= 0 (got {rs.progress_weight!r})")
        if rs.preset == "paper" and rs.progress_weight != 0.0:
            raise ValueError(
                f"preset 'paper' is rules only: progress_weight must be 0 (got {rs.progress_weight}); "
                "use preset 'progress' for a progress term"
            )
        if any(not (math.isfinite(r.scale) and r.scale > 0.0) for r in self.rules):
            raise ValueError(f"rule scales must be finite numbers > 0 (got {[r.scale for r in self.rules]!r})")
        self.progress_weight = rs.progress_weight if rs.preset in ("progress", "robustness") else 0.0
        self.step_length = step_length
        #: every rule's robustness is computed each step (preset robustness, or asked for)
        self.robust: bool = bool(robustness) or rs.preset == "robustness"
        self._robust_reward = rs.preset == "robustness"
        #: rule robustness is clipped to the labels' range, +-relation_range (a rule's robustness is a min / max
        #: of label robustness values, so only the infinities of empty windows and constants change)
        self._rob_cap = self.label_params.relation_range
        self.labelers: dict[str, Labeler] = {
            e: Labeler(e, self.label_params, net_file=net_file, robust=self.robust) for e in self.egos
        }
        self.monitors: dict[str, tuple[RuleMonitor, ...]] = {
            e: tuple(
                RuleMonitor(r.formula, r.name, r.weight, known_atoms=KNOWN_ATOMS, step_length=step_length,
                            robust=self.robust)
                for r in self.rules
            )
            for e in self.egos
        }
        #: rule name -> delay [steps] of its verdicts (0 but for future-bounded rules)
        self.delays: dict[str, int] = {m.name: m.delay for m in self.monitors[self.egos[0]]} if self.egos else {}
        self._rplan = {
            e: tuple((m, m.name, -m.weight, m.weight, r.scale) for m, r in zip(self.monitors[e], self.rules))
            for e in self.egos
        }
        self._egos_plan = tuple(
            (
                e,
                self.labelers[e],
                tuple((m.step, m.name, -m.weight) for m in self.monitors[e]),
                {m.name: 0.0 for m in self.monitors[e]},
            )
            for e in self.egos
        )
        self._events: list[ViolationEvent] = []
        self._world_dt = step_length if step_length is not None else 1.0  # [s] the world's step, seen in step()
        self._progress: dict[str, float] = {}
        self._last: dict[str, tuple[int, float]] = {}
        self._first_step: dict[str, int] = {}
        self._finished = False

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, egos: Sequence[str] | None = None, *, robustness: bool = False
    ) -> RuleBook:
        """The scenario's rules, label parameters and reward preset for its egos (or the ``egos`` given)."""
        ids = tuple(v.id for v in scenario.egos) if egos is None else tuple(egos)
        return cls(scenario.rules, ids, scenario.labels, scenario.reward, net_file=str(scenario.net_file),
                   step_length=scenario.step_length, robustness=robustness)

    # ----------------------------------------------------------------------------------------------- episode
    def reset(self) -> None:
        """Start a new episode: monitors, labelers, progress and events are cleared."""
        for e in self.egos:
            self.labelers[e].reset()
            for m in self.monitors[e]:
                m.reset()
        self._events = []
        self._progress = {}
        self._last = {}
        self._first_step = {}
        self._finished = False

    def step(self, world: Any) -> dict[str, StepRewards]:
        """Labels, rule verdicts and reward terms of every present ego in the current world state."""
        if self._finished:
            raise RuntimeError("RuleBook.step() after finish(); call reset() to start a new episode")
        states = world.states
        now = world.time
        sim_step = int(round(now / world.step_length))
        self._world_dt = world.step_length
        out: dict[str, StepRewards] = {}
        pw = self.progress_weight
        progress = self._progress
        last = self._last
        for ego, labeler, plan, zeros in self._egos_plan:
            st = states[ego]
            if not st.present:
                continue
            labels = labeler.compute(world)
            per_rule = zeros.copy()
            violated: tuple[str, ...] = ()
            total = 0.0
            rob_out: dict[str, float] = {}
            if self.robust:
                total, violated = self._step_robust(ego, labels, labeler.robustness, per_rule, rob_out)
            else:
                for step, name, penalty in plan:
                    if step(labels) is _VIOLATED:
                        per_rule[name] = penalty
                        total += penalty
                        violated += (name,)
            if ego not in last:
                self._first_step[ego] = sim_step
            if violated:
                first = self._first_step[ego]
                delays = self.delays
                for name in violated:
                    lag = delays[name]
                    if lag:  # a future-bounded rule judges the state `lag` steps back
                        at = sim_step - lag
                        self._events.append(ViolationEvent(ego, name, at, now - lag * world.step_length, at - first))
                    else:
                        self._events.append(ViolationEvent(ego, name, sim_step, now, sim_step - first))
            prog = st.progress
            dm = prog - progress.get(ego, 0.0)
            progress[ego] = prog
            last[ego] = (sim_step, now)
            pr = pw * dm
            out[ego] = StepRewards(total + pr, per_rule, pr, dm, labels, violated, rob_out)
        return out

    def _step_robust(
        self, ego: str, labels: dict[str, bool], rob: dict[str, float], per_rule: dict[str, float],
        rob_out: dict[str, float],
    ) -> tuple[float, tuple[str, ...]]:
        """Monitors with robustness; the reward terms of the preset (robustness, or the Boolean penalties)."""
        total = 0.0
        violated: tuple[str, ...] = ()
        by_robustness = self._robust_reward
        cap = self._rob_cap
        for m, name, penalty, weight, scale in self._rplan[ego]:
            bad = m.step(labels, rob) is _VIOLATED
            r = m.last_robustness
            # +-inf (an empty window, a constant) to the labels' clipping range; NaN stays (no position judged)
            if r > cap:
                r = cap
            elif r < -cap:
                r = -cap
            rob_out[name] = r
            if bad:
                violated += (name,)
            if by_robustness and r == r:  # not NaN
                x = r / scale
                term = weight * (1.0 if x > 1.0 else (-1.0 if x < -1.0 else x))
            elif bad:
                term = penalty
            else:
                continue
            per_rule[name] = term
            total += term
        return total, violated

    def finish(self) -> dict[str, float]:
        """End the episode: resolve undecided rules; returns each ego's extra reward (<= 0) to add to its last one.

        G-rules never add anything (their violations are counted at the offending step). A rule that is still
        waiting for an obligation (e.g. ``F rightmost_lane`` after a lane change) is violated at the last step:
        its ``-weight`` is returned here and a `ViolationEvent` with ``at_finish=True`` is recorded. Idempotent.
        Egos that never had a step are left out.
        """
        extra: dict[str, float] = {}
        for ego in self.egos:
            if ego not in self._last:
                continue
            sim_step, now = self._last[ego]
            first = self._first_step[ego]
            add = 0.0
            for m, r in zip(self.monitors[ego], self.rules):
                before = m.violations
                m.finish()
                new = m.violations - before
                if self._robust_reward and m.tail_robustness:  # the positions judged only now
                    for value in m.tail_robustness:
                        x = value / r.scale
                        add += m.weight * (1.0 if x > 1.0 else (-1.0 if x < -1.0 else x))
                elif new:
                    add -= m.weight * new
                if not new:
                    continue
                if m.delay == 0:
                    self._events.append(ViolationEvent(ego, m.name, sim_step, now, sim_step - first, at_finish=True))
                    continue
                for pos in m.violation_steps[-new:]:  # the positions of the last `delay` steps that failed
                    at = first + pos
                    self._events.append(
                        ViolationEvent(ego, m.name, at, now - (sim_step - at) * self._world_dt, pos, at_finish=True)
                    )
            extra[ego] = add
        self._finished = True
        return extra

    # ------------------------------------------------------------------------------------------- evaluation
    def compliance(self) -> dict[str, dict[str, float]]:
        """ego -> rule -> fraction of the ego's steps at which the rule holds (NaN before its first step)."""
        return {e: {m.name: m.compliance for m in self.monitors[e]} for e in self.egos}

    def violations(self) -> dict[str, dict[str, int]]:
        """ego -> rule -> number of counted violations."""
        return {e: {m.name: m.violations for m in self.monitors[e]} for e in self.egos}

    def steps(self) -> dict[str, int]:
        """ego -> number of its labelled steps this episode."""
        return {e: (self.monitors[e][0].steps if self.monitors[e] else 0) for e in self.egos}

    def events(self) -> list[ViolationEvent]:
        """Every counted violation of this episode, in time order (ties: ego order, then rule order)."""
        ego_rank = {e: i for i, e in enumerate(self.egos)}
        rule_rank = {r.name: i for i, r in enumerate(self.rules)}
        return sorted(self._events, key=lambda ev: (ev.step, ego_rank[ev.ego], rule_rank[ev.rule]))

    def __repr__(self) -> str:
        return (
            f"RuleBook(rules={[r.name for r in self.rules]}, egos={list(self.egos)}, "
            f"preset={self.reward_spec.preset!r}, progress_weight={self.progress_weight})"
        )
