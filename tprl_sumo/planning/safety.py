"""Emergency brake: an independent last-resort check every simulation step.

It looks at every vehicle ahead whose footprint overlaps the lateral corridor the ego occupies now or will
occupy over the next `corridor_horizon` seconds of its plan, and fires when either
- the bumper gap is below `min_gap` [m], or
- the time to collision (gap / closing speed) is below `ttc` [s], or
- braking with `emergency_decel` (after one step of reaction) no longer stops the ego within the gap plus the
  leader's own braking distance at `other_decel` (the bumper gap is below `tprl_sumo.geometry.safe_distance`
  with reaction time = one step and `min_gap`, the rule the `sd_front` label uses).
A second, geometric check covers traffic that is not ahead on the ego's own route -- crossing or merging at a
junction, possibly on another pass of the same lap: the ego's footprint predicted along its reference path and
every nearby vehicle's footprint predicted along its own lane (covering circles, every `predict_dt` over
`predict_horizon`) must not overlap within the ego's stopping time plus `predict_slack`.
While it fires, full braking overrides the MPC; it releases when no condition holds for `release_steps` steps.
Every activation (rising edge) is counted and its time recorded: a test metric of the paper.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from tprl_sumo.geometry import safe_distance

__all__ = ["EmergencyBrakeConfig", "EmergencyBrake", "Neighbour"]


@dataclass(frozen=True)
class EmergencyBrakeConfig:
    """Trigger thresholds of the emergency brake."""

    min_gap: float = 0.05  # [m] bumper gap that always triggers
    ttc: float = 1.0  # [s] time-to-collision threshold
    other_decel: float = 2.0  # [m/s^2] braking assumed for the vehicle ahead (its worst case)
    lateral_margin: float = 0.03  # [m] added to both half-widths in the overlap test
    corridor_horizon: float = 1.0  # [s] how far ahead in the plan the ego's lateral corridor reaches
    release_steps: int = 5  # steps without a trigger before the brake lets go
    predict_range: float = 2.5  # [m] vehicles closer than this (centres) get the footprint prediction check
    predict_horizon: float = 2.0  # [s]
    predict_dt: float = 0.1  # [s]
    predict_slack: float = 0.5  # [s] added to the stopping time within which a predicted overlap triggers
    predict_margin: float = 0.02  # [m] added to the circles' radii

    #: how each setting follows the vehicle and net (tprl_sumo.scaling)
    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {
        "min_gap": "body", "lateral_margin": "body", "predict_range": "travel", "predict_margin": "body",
    }
    #: (other_decel: the vehicle ahead's braking, set from the scenario's label parameters by the driver)
    UNSCALED: ClassVar[tuple[str, ...]] = ("ttc", "other_decel", "corridor_horizon", "release_steps",
                                           "predict_horizon", "predict_dt", "predict_slack")


@dataclass(frozen=True)
class Neighbour:
    """Another vehicle in the ego's route frame: r_s = its centre minus the ego's along s [m], d its offset [m]."""

    vid: str
    r_s: float
    d: float
    speed: float
    length: float
    width: float


@dataclass
class EmergencyBrake:
    """Stateful trigger with activation counting (rising edges)."""

    config: EmergencyBrakeConfig = field(default_factory=EmergencyBrakeConfig)
    active: bool = False
    activations: int = 0
    activation_times: list[float] = field(default_factory=list)
    reason: str = ""
    _quiet: int = 0

    def reset(self) -> None:
        self.active = False
        self.activations = 0
        self.activation_times = []
        self.reason = ""
        self._quiet = 0

    def threat(self, speed: float, decel: float, length: float, width: float, d_lo: float, d_hi: float,
               neighbours: list[Neighbour], dt: float) -> str:
        """Why braking is needed now ('' if it is not). d_lo..d_hi is the ego centre's lateral corridor [m]."""
        return self.threat_rows(speed, decel, length, width, d_lo, d_hi,
                                [(o.vid, o.r_s, o.d, o.speed, o.length, o.width) for o in neighbours], dt)

    def threat_rows(self, speed: float, decel: float, length: float, width: float, d_lo: float, d_hi: float,
                    rows: list[tuple[str, float, float, float, float, float]], dt: float) -> str:
        """`threat` with each neighbour as a plain tuple (vid, r_s, d, speed, length, width) (the per-step path)."""
        c = self.config
        for vid, r_s, d, v_o, len_o, width_o in rows:
            if r_s <= 0.0:
                continue
            half_w = 0.5 * (width + width_o) + c.lateral_margin
            if d + half_w < d_lo or d - half_w > d_hi:
                continue
            gap = r_s - 0.5 * (length + len_o)
            if gap < c.min_gap:
                return f"gap {gap:.3f} m to {vid}"
            closing = speed - v_o
            if closing > 1e-6 and gap / closing < c.ttc:
                return f"ttc {gap / closing:.2f} s to {vid}"
            # the ego reacts after one step, then brakes at `decel`; the leader brakes at once at other_decel
            if gap < safe_distance(speed, v_o, dt, decel, c.other_decel, c.min_gap):
                return f"cannot stop behind {vid} (gap {gap:.3f} m)"
        return ""

    def overlap_threat(self, ego_xy, other_xy, radius_ego: float, radius_other: float, times, speed: float,
                       decel: float, vid: str) -> str:
        """Predicted footprint overlap with one vehicle (see the module docstring); '' if none soon enough.

        ego_xy (K, n, 2) and other_xy (K, m, 2): covering-circle centres at `times` (K,) [s from now].
        """
        import numpy as np

        c = self.config
        d2 = np.sum((ego_xy[:, :, None, :] - other_xy[:, None, :, :]) ** 2, axis=-1)
        reach = radius_ego + radius_other + c.predict_margin
        hit = np.nonzero((d2 < reach * reach).any(axis=(1, 2)))[0]
        if not len(hit):
            return ""
        t_hit = float(times[hit[0]])
        if t_hit <= speed / decel + c.predict_slack:
            return f"predicted overlap with {vid} in {t_hit:.1f} s"
        return ""

    def update(self, now: float, reason: str) -> bool:
        """Feed this step's threat; returns whether the brake is active."""
        if reason:
            self._quiet = 0
            self.reason = reason
            if not self.active:
                self.active = True
                self.activations += 1
                self.activation_times.append(now)
        elif self.active:
            self._quiet += 1
            if self._quiet >= self.config.release_steps:
                self.active = False
                self.reason = ""
        return self.active
