"""Hand-written high-level policies over the driver's command interface.

- `KeepPolicy`: never change lanes (the ego follows the slower vehicle ahead forever).
- `RulePolicy`: the paper's hand-crafted reference, a two-state machine: in the right lane, change left when a
  slower leader is close and the left lane is free around the ego; in a left lane, go back right as soon as the
  right lane is free again (the overtaken vehicle a safe distance behind, nobody close ahead).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from tprl_sumo.planning.commands import Command
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.scaling import Scale, scaled
from tprl_sumo.sim.observation import relative_to
from tprl_sumo.sim.world import World

__all__ = ["KeepPolicy", "RulePolicy", "POLICIES", "make_policy"]


class KeepPolicy:
    """Always stay."""

    name = "keep"

    def act(self, world: World, vid: str, driver: PlannerDriver) -> int:
        return Command.STAY


@dataclass
class RulePolicy:
    """Overtake a slower leader on the left, return right when the right lane is free.

    Distances are bumper gaps [m] along the route, model-car values scaled to each ego as distances driven
    (tprl_sumo.scaling: x desired speed / 0.556 m/s).
    """

    trigger_gap: float = 1.0  # change left when the slower leader is closer than this
    slower_by: float = 0.05  # [m/s] the leader counts as slower when below our desired speed by this
    left_free_behind: float = 1.0  # the left lane must be free this far behind ...
    left_free_ahead: float = 2.0  # ... and this far ahead
    right_free_behind: float = 0.8  # go back right when the right lane is free this far behind ...
    right_free_ahead: float = 1.5  # ... and this far ahead
    cooldown: float = 0.5  # [s] after a refused command, wait this long before asking again
    name: str = "rule"
    _per_vehicle: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {
        "trigger_gap": "travel", "slower_by": "speed", "left_free_behind": "travel", "left_free_ahead": "travel",
        "right_free_behind": "travel", "right_free_ahead": "travel",
    }
    UNSCALED: ClassVar[tuple[str, ...]] = ("cooldown", "name")

    def for_vehicle(self, world: World, vid: str) -> RulePolicy:
        """These thresholds scaled to vehicle `vid` (computed once per vehicle and geometry)."""
        st = world.states[vid]
        hit = self._per_vehicle.get(vid)
        if hit is None or hit[0] is not st.geometry or hit[1] is not st.spec:
            hit = self._per_vehicle[vid] = (st.geometry, st.spec, scaled(
                self, Scale.of(st.spec.length, st.geometry.lane_width, st.spec.desired_speed)))
        return hit[2]

    def _lane_gaps(self, world: World, vid: str, lane: int) -> tuple[float | None, float | None, float | None]:
        """(gap ahead, speed of that vehicle, gap behind) to the nearest vehicles in `lane` [m, m/s, m]."""
        me = world.states[vid]
        lo, hi = me.geometry.lane_bounds(lane)
        ahead = behind = None
        v_ahead = None
        for o in world.others(vid):
            rel = relative_to(me, o)
            if rel is None:
                continue
            d = me.d + rel[1]
            if not (lo - 0.5 * o.spec.width < d < hi + 0.5 * o.spec.width):
                continue
            gap = abs(rel[0]) - 0.5 * (me.spec.length + o.spec.length)
            if rel[0] >= 0:
                if ahead is None or gap < ahead:
                    ahead, v_ahead = gap, o.speed
            elif behind is None or gap < behind:
                behind = gap
        return ahead, v_ahead, behind

    def act(self, world: World, vid: str, driver: PlannerDriver) -> int:
        if driver.executing:
            return Command.STAY
        p = self.for_vehicle(world, vid)
        if p is not self:
            return p.decide(world, vid, driver)
        return self.decide(world, vid, driver)

    def decide(self, world: World, vid: str, driver: PlannerDriver) -> int:
        """The decision with these thresholds as they are (`act` first scales them to the vehicle)."""
        if driver.last_refusal_time is not None and world.time - driver.last_refusal_time < self.cooldown:
            return Command.STAY
        lane = driver.lane
        n_lanes = world.states[vid].geometry.n_lanes
        desired = world.states[vid].spec.desired_speed
        ahead, v_ahead, _ = self._lane_gaps(world, vid, lane)
        if lane + 1 < n_lanes and ahead is not None and ahead < self.trigger_gap and (
            v_ahead is not None and v_ahead < desired - self.slower_by
        ):
            l_ahead, _, l_behind = self._lane_gaps(world, vid, lane + 1)
            if (l_ahead is None or l_ahead > self.left_free_ahead) and (
                l_behind is None or l_behind > self.left_free_behind
            ):
                return Command.LEFT
        if lane > 0:
            r_ahead, _, r_behind = self._lane_gaps(world, vid, lane - 1)
            if (r_ahead is None or r_ahead > self.right_free_ahead) and (
                r_behind is None or r_behind > self.right_free_behind
            ):
                return Command.RIGHT
        return Command.STAY


POLICIES = {"keep": KeepPolicy, "rule": RulePolicy}


def make_policy(name: str):
    """A hand-written policy by name ('keep' or 'rule')."""
    try:
        return POLICIES[name]()
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(sorted(POLICIES))}") from None
