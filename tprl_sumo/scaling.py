"""Scale-free settings: every length, speed and tolerance of the stack follows from the vehicle and the net.

The driver, planner, MPC, brake, observation and label settings were tuned on the paper's 1:8 model cars
(`REFERENCE`: a 0.5 m car in 0.5 m lanes at 0.556 m/s). Each setting declares what it measures, its *dimension*,
and `scaled` multiplies it by the ratio of the scenario's quantity to the reference one. Time stays time (a
headway of 1 s, an MPC step of 0.1 s, a 12 s prediction are the same on a model car and on a car): so a distance
driven in a given time scales with the speed, a body gap with the vehicle's length, a lateral tolerance with the
lane width, and a curvature of a lane change (lateral / longitudinal^2) with lane / speed^2.

At the reference scale every factor is exactly 1.0, so the model-car maps behave bit for bit as before.
`docs/scenarios.md` ("Scale") lists every setting with its rule (`scaling_table()` renders it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar

__all__ = ["REFERENCE", "DIMENSIONS", "Scale", "scaled", "scaling_table"]


@dataclass(frozen=True)
class Reference:
    """The model car the defaults were tuned on."""

    length: float = 0.5  # [m] vehicle length
    lane_width: float = 0.5  # [m]
    speed: float = 0.556  # [m/s] the ego's desired speed


REFERENCE = Reference()

#: dimension -> (what it is, how its factor is made from the body b, lane w and speed v ratios)
DIMENSIONS: dict[str, str] = {
    "time": "a duration [s]: unchanged",
    "angle": "an angle [rad] or a count: unchanged",
    "body": "a gap or margin between bodies [m]: x vehicle length / 0.5 m",
    "lane": "a lateral distance or tolerance [m]: x lane width / 0.5 m",
    "travel": "a distance driven in a given time [m]: x desired speed / 0.556 m/s",
    "speed": "a speed [m/s]: x desired speed / 0.556 m/s",
    "accel": "an acceleration at the same time scale [m/s^2]: x desired speed / 0.556 m/s",
    "heading": "a lane-change heading (lateral / longitudinal) [rad]: x lane / speed ratio",
    "curvature": "a lane-change curvature (lateral / longitudinal^2) [1/m]: x lane / speed^2 ratio",
    "bins": "a count of heading bins: / the heading ratio (rounded)",
    "samples": "a count of samples along a distance driven: x speed / body ratio (rounded)",
    "per_heading": "a cost weight per unit heading [1/rad]: / heading ratio",
    "per_curvature": "a cost weight per unit curvature [m]: / curvature ratio",
    "per_lane2": "a cost weight per squared lateral error [1/m^2]: / lane ratio^2",
    "per_travel2": "a cost weight per squared travel, speed or acceleration error: / speed ratio^2",
    "per_heading2": "a cost weight per squared heading error [1/rad^2]: / heading ratio^2",
}


@dataclass(frozen=True)
class Scale:
    """Ratios of a vehicle and its net to the reference model car (all 1.0 at the reference)."""

    body: float = 1.0
    lane: float = 1.0
    speed: float = 1.0

    @classmethod
    def of(cls, length: float, lane_width: float, desired_speed: float) -> Scale:
        """The scale of a vehicle `length` [m] driving at `desired_speed` [m/s] in lanes `lane_width` [m] wide."""
        if length <= 0 or lane_width <= 0 or desired_speed <= 0:
            raise ValueError(f"Scale.of needs positive length, lane width and speed, got {length!r}, "
                             f"{lane_width!r}, {desired_speed!r}")
        return cls(length / REFERENCE.length, lane_width / REFERENCE.lane_width, desired_speed / REFERENCE.speed)

    @property
    def is_reference(self) -> bool:
        return self.body == 1.0 and self.lane == 1.0 and self.speed == 1.0

    def factor(self, dim: str) -> float:
        """The multiplier of a setting of dimension `dim` (see DIMENSIONS)."""
        b, w, v = self.body, self.lane, self.speed
        if dim in ("time", "angle"):
            return 1.0
        if dim == "body":
            return b
        if dim == "lane":
            return w
        if dim in ("travel", "speed", "accel"):
            return v
        if dim == "heading":
            return w / v
        if dim == "curvature":
            return w / (v * v)
        if dim in ("bins", "per_heading"):
            return v / w
        if dim == "samples":
            return v / b
        if dim == "per_curvature":
            return (v * v) / w
        if dim == "per_lane2":
            return 1.0 / (w * w)
        if dim == "per_travel2":
            return 1.0 / (v * v)
        if dim == "per_heading2":
            return (v * v) / (w * w)
        raise KeyError(f"unknown dimension {dim!r}; known: {', '.join(DIMENSIONS)}")

    def apply(self, dim: str, value: Any) -> Any:
        """`value` (a number, or a tuple of numbers) scaled as a setting of dimension `dim`."""
        f = self.factor(dim)
        if f == 1.0:
            return value
        if isinstance(value, tuple):
            return tuple(x * f for x in value)
        if dim in ("bins", "samples"):
            return max(int(value), round(value * f))
        return value * f


C = TypeVar("C")


def scaled(config: C, scale: Scale) -> C:
    """A copy of the settings dataclass `config` with every field of its `SCALING` table scaled; nested
    settings dataclasses are scaled too. Fields not in the table must be listed in its `UNSCALED`."""
    if scale.is_reference:
        return config
    table: dict[str, str | tuple[str, ...]] = getattr(type(config), "SCALING", {})
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(config):  # type: ignore[arg-type]
        value = getattr(config, f.name)
        if f.name in table:
            dim = table[f.name]
            if isinstance(dim, tuple):  # a tuple of settings of different dimensions, element by element
                changes[f.name] = tuple(scale.apply(d, x) for d, x in zip(dim, value, strict=True))
            elif value is not None:
                changes[f.name] = scale.apply(dim, value)
        elif dataclasses.is_dataclass(value) and hasattr(type(value), "SCALING"):
            changes[f.name] = scaled(value, scale)
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


def scaling_table(*configs: type) -> str:
    """A Markdown table of the settings classes' scaled fields: class, field, reference value, rule."""
    rows = ["| setting | reference value | scales as |", "| --- | --- | --- |"]
    for cls in configs:
        defaults = cls()
        for name, dim in cls.SCALING.items():  # type: ignore[attr-defined]
            rule = "; ".join(DIMENSIONS[d] for d in dim) if isinstance(dim, tuple) else DIMENSIONS[dim]
            rows.append(f"| `{cls.__name__}.{name}` | `{getattr(defaults, name)!r}` | {rule} |")
    return "\n".join(rows)
