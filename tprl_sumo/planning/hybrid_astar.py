"""Time-dependent hybrid A* for lane changes on a road corridor.

Plans from the ego's current rear-axle state into the commanded lane, against the road boundary and against
every other vehicle's predicted footprint over time (each sample of a candidate motion is stamped with its
time and tested against the prediction at that time), in the spirit of Folkers et al. (2020).

Search
    Nodes are rear-axle poses with speed and time. Children come from forward-only constant-curvature arcs
    (precomputed once in the body frame for a table of curvatures; per node a handful is picked around the
    local lane curvature, so the same offsets work on straights, on the oval's curves and through junction
    turns) combined with three speed choices (accelerate, keep, brake). The primitives of `batch` open nodes
    are checked in one numpy broadcast: ego covering circles against the road's lateral range (projection onto
    the route in a small window around each sample's expected arc length) and against each obstacle's oriented
    box at the sample's time (stretched by the distance it covers between two ego samples), plus the gap rules
    below. Cost = travel time (+ speed-deficit, curvature and curvature-change terms); heuristic = remaining
    distance to the goal region / speed + lateral offset + heading error. Closed set: (x, y, heading, speed)
    bins.

Analytic expansion
    Quintic lateral profiles d(s) onto the target lane centre (several lengths x several speed profiles) are
    generated in Frenet coordinates on a smoothed reference and checked exactly like the primitives. From the
    start node: immediate changes first, then delayed ones (keep the lane for 0.5-4 m, e.g. crawl until a gap
    in the target lane arrives, then accelerate while changing); afterwards one shot from the best node of
    every batch. The first acceptable shot closes the search; on an empty road that is the first one.

Lane-change geometry (why ~3 m)
    ``lane_change_length = 3.0`` [m] is the nominal length of a full-lane (0.5 m) quintic change: peak lateral
    acceleration ~ 5.77 * 0.5 / 3^2 * v^2 = 0.1 m/s^2 at 0.556 m/s, and 3 m at 0.556 m/s take 5.4 s, i.e.
    about N = 300 simulation steps of 0.02 s as in the paper (one trajectory per high-level action period).
    Shorter shots (down to 0.55 x) are chosen when the leader is close.

Gap rules (the speed profile respects the leader)
    Whenever the ego's lateral band (covering circles' d range) overlaps the lane band of another vehicle that
    drives along the route:
    - ahead of the ego: bumper gap >= front_min_gap + front_time_gap * v + max(v - v_other, 0)^2 / (2 decel);
    - behind the ego and not in the start lane: gap >= rear_min_gap + rear_time_gap * v_other
      + max(v_other - v, 0)^2 / (2 decel).
    So the ego never closes in on the leader (start lane, while it still overlaps it) or on the vehicle ahead in
    the target lane closer than a safe gap, and slows down to their speed when needed. A start state that
    already breaks a rule is refused as 'unsafe': the lane-keeping follower must keep at least this gap
    (0.15 m + 0.3 s * v at equal speeds with the defaults).

Integration contract
    - Build one `Corridor` per route (`Corridor.from_route(route_geometry)`) and one `HybridAStar` per corridor.
    - `plan(start_state, t0, target_lane, obstacles, leader_speed, desired_speed, s_hint)`: state = rear axle
      [x, y, psi, v]; t0 = absolute sim time of that state; obstacles = every nearby vehicle (the leader too),
      predicted from t0 over >= `horizon` (constant-velocity extrapolation past their last sample), centre
      poses; give them s/d (`predict_along_frame`) so the gap rules use route coordinates directly; pass
      `s_hint` (the ego's route s) on routes that drive a road twice (the crossroad lap).
    - The result's `Trajectory` is rear-axle, uniformly sampled every `output_dt` from t0, ends on the target
      lane centre aligned with it, at its final planned speed (maybe below the desired one): switch to lane
      keeping / following in the target lane after its end. `kappa` is the planned path curvature (steering
      feed-forward atan(wheelbase * kappa)); A*-prefixed plans have curvature steps between primitives.
    - ok=False (reason 'no lane on that side', 'off road', 'unsafe', 'no path', 'timeout'): keep the lane.

Refusals proven before the search
    A blocked target lane would otherwise cost the whole work budget. Before searching, `_goal_gaps` tests a
    necessary condition of every plan the search can accept: its last sample lies in the goal region on the
    target lane centre, where the gap rules apply to every vehicle of the target lane, so at some time of the
    horizon that lane must leave the ego's body a gap of at least its length + front_min_gap + rear_min_gap
    (+ the rear time gap) at a route position the ego can have reached by then (at most max(v_hi, v0) x time
    of path, in route s at most that plus the projection's jumps on the inner side of bends). When no such
    window exists the plan is refused at once as 'no path' with `refuted_by` = 'target lane gap' (or 'goal off
    road' when the goal region lies beyond an open road's end) and no work spent. The condition only uses the
    obstacle table the search checks against and bounds of what the search's own checks require, so it never
    refuses a request the search could solve (`prove_refusals=False` turns it off).

Units: metres, seconds, radians; times are absolute simulation times.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from tprl_sumo.geometry import quintic_step
from tprl_sumo.planning.commands import Refusal
from tprl_sumo.planning.road import Corridor, ObstaclePrediction, predict_along_frame
from tprl_sumo.planning.vehicle import VehicleParams

__all__ = [
    "Corridor",
    "ObstaclePrediction",
    "predict_along_frame",
    "PlannerConfig",
    "Trajectory",
    "PlanResult",
    "HybridAStar",
]

FloatArray = NDArray[np.float64]
_TWO_PI = 2.0 * math.pi


def _gather(a: np.ndarray, idx: tuple[np.ndarray, ...], shape: tuple[int, ...] | None = None) -> np.ndarray:
    """a[idx] for an `a` that is broadcastable to the indexed shape (its size-1 axes are indexed with 0); extra
    trailing axes of `a` are kept. `idx` are equal-length index arrays (e.g. from np.nonzero) into an array of
    leading shape `shape` (when given and `a` has it, a plain a[idx])."""
    if shape is not None and a.shape[:len(idx)] == shape[:len(idx)]:
        return a[idx]
    zero = np.zeros_like(idx[0])
    pad = max(len(idx) - a.ndim, 0)
    sel = tuple(zero if a.shape[d - pad] == 1 else i for d, i in enumerate(idx) if d >= pad and d - pad < a.ndim)
    return a[sel]


def _same_profile(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Speed profiles that agree in every field: both non-finite, or both finite and within 1e-3."""
    for x, y in zip(a, b):
        if x == y:
            continue
        fx, fy = math.isfinite(x), math.isfinite(y)
        if fx != fy or (fx and abs(x - y) > 1e-3):
            return False
    return True


def _unwrap(p: FloatArray, period: float) -> FloatArray:
    """np.unwrap(p, period=period) of a 1-D array, bit for bit; without a step of half a period or more (the usual
    case along a plan) that is p with 0.0 added after its first element, which needs no modulo."""
    if len(p) > 1 and np.abs(np.diff(p)).max() < 0.5 * period:
        up = p.copy()
        up[1:] += 0.0
        return up
    return np.unwrap(p, period=period)


def _interp_rows(x: FloatArray, xp: FloatArray, fp: FloatArray) -> FloatArray:
    """np.interp(x, xp, fp[i]) for every row i of fp (M, len(xp)) at once, bit for bit: numpy's formula
    slope * (x - xp[j]) + fp[j] with slope = (fp[j+1] - fp[j]) / (xp[j+1] - xp[j]), fp[j] where x == xp[j] and
    the end values outside [xp[0], xp[-1]]. xp increasing, len >= 2, no NaN."""
    n = len(xp)
    j = np.searchsorted(xp, x, side="right") - 1
    jc = np.minimum(np.maximum(j, 0), n - 2)
    xa, xb = xp[jc], xp[jc + 1]
    fa = fp[:, jc]
    out = (fp[:, jc + 1] - fa) / (xb - xa) * (x - xa) + fa
    out = np.where((j >= 0) & (j < n - 1) & (xa == x), fa, out)
    out = np.where(j < 0, fp[:, :1], out)
    return np.where(j >= n - 1, fp[:, -1:], out)


# ============================================================================================== configuration
@dataclass
class PlannerConfig:
    """Hybrid A* settings (defaults tuned for the 1:8 model cars: 0.5 m lanes, 0.28-0.56 m/s)."""

    work_budget: int = 30_000
    """Search budget per plan [checked candidate samples: one sample = one pose of one candidate motion tested
    against the road and the obstacle table]; when the next step would exceed it the plan fails with reason
    'timeout'. Counted, not timed, so that one seed gives one trajectory on a loaded machine too. A median plan
    uses ~1.8k samples (~2.5 ms); spending all 30k takes ~30 ms with a few vehicles around, ~100 ms with thirty
    (`tprl bench planner` prints both). Blocked target lanes are usually refused before the search
    (`prove_refusals`), without spending any."""
    time_budget_ms: float | None = None
    """Optional wall-clock cap per plan [ms] on top of the work budget (None: off). With a cap, plans depend on
    the machine's speed and load; use it only where a real-time bound matters more than reproducibility."""
    prove_refusals: bool = True
    """Before the search, test necessary conditions of any plan the search could accept (the target lane has a
    gap at some time of the horizon where the plan could end, see `HybridAStar._goal_gaps`); when one fails the
    plan is refused at once as 'no path' (`PlanResult.refuted_by` names it) instead of spending the budget.
    Never changes a plan that the search finds (False: always search, e.g. to exercise the budget)."""
    heading_bins: int = 72
    """Heading bins of the closed set (72 = 5 deg)."""
    xy_cell: float = 0.1
    """Position cell of the closed set [m] (a primitive always leaves its cell)."""
    speed_cell: float = 0.1
    """Speed cell of the closed set [m/s]."""
    primitive_length: float = 0.3
    """Arc length of one motion primitive [m]."""
    primitive_samples: int = 4
    """Collision-checked samples per primitive (end included, start excluded)."""
    curvature_offsets: tuple[float, ...] = (0.0, 0.15, -0.15, 0.35, -0.35, 0.7, -0.7)
    """Primitive curvatures relative to the local lane curvature [1/m] (clipped to the steering limit)."""
    curvature_table: int = 81
    """Size of the precomputed curvature table (primitives snap to it)."""
    n_circles: int = 3
    """Covering circles of the ego footprint (odd: the middle one is the body centre)."""
    safety_margin: float = 0.05
    """Clearance between the ego's covering circles and other vehicles' boxes [m] at the checked samples; it
    also absorbs the ego's motion between samples (<= 0.0375 m with the defaults), other vehicles' motion is
    covered by stretching their boxes."""
    road_margin: float = 0.0
    """Clearance between the ego's covering circles and the road boundary [m] (circles already bulge ~2.5 cm
    beyond the body sides)."""
    horizon: float = 15.0
    """Latest arrival in the goal region after the plan's start time [s]; also the span of the internal
    obstacle table (predictions shorter than this are extrapolated at constant velocity)."""
    obstacle_dt: float = 0.05
    """Time step of the internal obstacle-pose table [s] (poses are interpolated linearly in between)."""
    lane_change_length: float = 3.0
    """Nominal length of a full-lane lateral shift [m] (shorter for partial shifts, ~ sqrt)."""
    shot_length_factors: tuple[float, ...] = (1.0, 0.75, 1.35, 0.55, 1.8)
    """Analytic-expansion lengths relative to the nominal one."""
    shot_delays: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0)
    """Lane-keeping distances before a delayed lane change tried from the start node [m]."""
    shot_min_length: float = 0.6
    """Shortest analytic expansion [m]."""
    shot_ds: float = 0.075
    """Sample spacing of an analytic expansion along the route [m] (at its longest length)."""
    batch: int = 4
    """Open nodes expanded together in one numpy broadcast (1 = textbook A*)."""
    shot_every: int = 1
    """Try an analytic expansion from the best node of every this many batches (and at the start node)."""
    goal_d_tol: float = 0.05
    """Goal: |d - target lane centre| [m]."""
    goal_heading_tol: float = 0.1
    """Goal: |heading - lane heading| [rad]."""
    goal_s_min: float = 1.0
    """Goal: at least this far ahead of the start along the route [m]."""
    goal_s_max: float = 8.0
    """Goal: at most this far ahead of the start along the route [m]."""
    accel: float = 0.3
    """Comfortable acceleration of the speed profile [m/s^2] (clipped to the vehicle's max_accel)."""
    decel: float = 0.5
    """Comfortable deceleration of the speed profile [m/s^2] (clipped to the vehicle's max_decel)."""
    min_speed: float = 0.1
    """Lowest planned speed [m/s] (a lane change never stops)."""
    front_min_gap: float = 0.15
    """Front gap rule: standstill bumper gap [m]."""
    front_time_gap: float = 0.3
    """Front gap rule: time headway [s]."""
    rear_min_gap: float = 0.1
    """Rear gap rule (cutting in ahead of a vehicle in another lane): bumper gap [m]."""
    rear_time_gap: float = 0.2
    """Rear gap rule: time headway of the follower [s]."""
    curvature_limit_factor: float = 1.0
    """Fraction of the steering-limited curvature tan(max_steer) / wheelbase the plan may use (1.0: the real
    crossroad's junction turns already need ~70 % of it in lane 0)."""
    w_speed: float = 1.0
    """Cost per second of travel, per unit of relative speed deficit below the desired speed."""
    w_curvature: float = 0.5
    """Cost per metre of travel and unit of curvature deviation from the lane [s m]."""
    w_curvature_change: float = 0.3
    """Cost per unit of curvature change between primitives [s m]."""
    w_lateral: float = 1.0
    """Heuristic cost per lane width of remaining lateral offset [s]."""
    w_heading: float = 0.5
    """Heuristic cost per radian of heading misalignment [s]."""
    heuristic_weight: float = 1.5
    """Inflation of the heuristic (> 1: greedier, faster, bounded sub-optimality)."""
    w_shot_length: float = 1.0
    """Shot selection: cost per unit |log(length / nominal length)|."""
    w_shot_speed: float = 1.0
    """Shot selection: cost per unit of relative time lost against the desired speed."""
    output_dt: float = 0.05
    """Time step of the returned trajectory [s]."""
    max_nodes: int = 20000
    """Hard cap on generated nodes (memory guard); exceeding it fails with 'no path'."""

    #: how each setting follows the vehicle and net (tprl_sumo.scaling; all factors are 1 on the model cars)
    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {
        "heading_bins": "bins", "xy_cell": "travel", "speed_cell": "speed", "primitive_length": "travel",
        "primitive_samples": "samples", "curvature_offsets": "curvature", "safety_margin": "body",
        "road_margin": "lane", "lane_change_length": "travel", "shot_delays": "travel", "shot_min_length": "travel",
        "shot_ds": "body", "goal_d_tol": "lane", "goal_heading_tol": "heading", "goal_s_min": "travel",
        "goal_s_max": "travel", "accel": "accel", "decel": "accel", "min_speed": "speed", "front_min_gap": "body",
        "rear_min_gap": "body", "w_curvature": "per_heading", "w_curvature_change": "per_curvature",
        "w_heading": "per_heading",
    }
    #: settings that are the same at every scale (counts, times, ratios, costs per second or per lane width)
    UNSCALED: ClassVar[tuple[str, ...]] = (
        "work_budget", "time_budget_ms", "prove_refusals", "curvature_table", "n_circles", "horizon", "obstacle_dt",
        "shot_length_factors", "batch", "shot_every", "front_time_gap", "rear_time_gap", "curvature_limit_factor",
        "w_speed", "w_lateral", "heuristic_weight", "w_shot_length", "w_shot_speed", "output_dt", "max_nodes",
    )

    def __post_init__(self) -> None:
        if self.n_circles < 1 or self.n_circles % 2 == 0:
            raise ValueError(f"PlannerConfig.n_circles must be odd and >= 1, got {self.n_circles!r}")
        if self.primitive_samples < 1 or self.primitive_length <= 0:
            raise ValueError("PlannerConfig.primitive_samples must be >= 1 and primitive_length > 0, got "
                             f"{self.primitive_samples!r}, {self.primitive_length!r}")
        if self.goal_s_max <= self.goal_s_min:
            raise ValueError(f"PlannerConfig.goal_s_max ({self.goal_s_max!r}) must exceed goal_s_min "
                             f"({self.goal_s_min!r})")
        if self.work_budget <= 0 or (self.time_budget_ms is not None and self.time_budget_ms <= 0) or \
                self.horizon <= 0 or self.obstacle_dt <= 0 or self.output_dt <= 0:
            raise ValueError("PlannerConfig work_budget, time_budget_ms, horizon, obstacle_dt and output_dt must be "
                             f"> 0, got {self.work_budget!r}, {self.time_budget_ms!r}, {self.horizon!r}, "
                             f"{self.obstacle_dt!r}, {self.output_dt!r}")


# ============================================================================================== results
@dataclass
class Trajectory:
    """Time-parameterised ego trajectory (REAR-AXLE convention), uniformly sampled every `PlannerConfig.output_dt`.

    Attributes: t [s, absolute], x, y [m], psi [rad, continuous/unwrapped], v [m/s], kappa [1/m] path curvature
    (feed-forward steering = atan(wheelbase * kappa)), s, d [m] route coordinates of the rear axle.
    """

    t: FloatArray
    x: FloatArray
    y: FloatArray
    psi: FloatArray
    v: FloatArray
    kappa: FloatArray
    s: FloatArray
    d: FloatArray

    @property
    def duration(self) -> float:
        """End time minus start time [s]."""
        return float(self.t[-1] - self.t[0])

    def __len__(self) -> int:
        return len(self.t)

    def states(self) -> FloatArray:
        """(T, 4) array of [x, y, psi, v]."""
        return np.stack([self.x, self.y, self.psi, self.v], axis=1)

    def sample(self, t: np.ndarray | float) -> FloatArray:
        """States [x, y, psi, v] (..., 4) at times t [s] (linear interpolation, held outside the time range)."""
        t = np.asarray(t, dtype=float)
        out = np.empty(t.shape + (4,))  # (np.stack of the four costs more than the interpolations)
        for i, a in enumerate((self.x, self.y, self.psi, self.v)):
            out[..., i] = np.interp(t, self.t, a)
        return out


@dataclass
class PlanResult:
    """Outcome of one plan.

    reason: 'ok' | 'no lane on that side' | 'off road' (start footprint outside the road) | 'unsafe' (start state
    already collides or violates a gap rule) | 'no path' (search space exhausted, or proven before the search:
    then `refuted_by` names the failed necessary condition and `work` is 0) | 'timeout' (budget spent).
    """

    ok: bool
    reason: str
    trajectory: Trajectory | None = None
    expansions: int = 0
    plan_ms: float = 0.0
    shots: int = 0
    detail: str = ""
    work: int = 0  #: checked candidate samples spent (what `PlannerConfig.work_budget` counts)
    start_state: np.ndarray | None = None
    t0: float | None = None
    refuted_by: str = ""  #: the necessary condition that refuted the request before the search ('' otherwise)


# ============================================================================================== internals
@dataclass
class _ObstacleTable:
    """Obstacle poses and route coordinates on a uniform time grid, built once per plan.

    col: 8 arrays (K, n): centre x, y [m], cos, sin of heading, unwrapped route s of the centre [m], speed along
    the route [m/s], low edge of its lane band [m] (+1e6 for vehicles not driving along the route: no gap rules),
    Cartesian speed [m/s].
    """

    t0: float
    dt: float
    K: int
    col: list[FloatArray]
    hx: FloatArray  # (n,) half length [m]
    hy: FloatArray  # (n,) half width [m]
    reach: FloatArray  # (n,) centre distance beyond which the bodies cannot touch (before stretching) [m]
    # pairs of columns stacked (2, K, n) and their row differences (2, K - 1, n), gathered with one `take`:
    # x, y; cos, sin; s, route speed
    xy: FloatArray = field(init=False)
    dxy: FloatArray = field(init=False)
    cs: FloatArray = field(init=False)
    dcs: FloatArray = field(init=False)
    sv: FloatArray = field(init=False)
    dsv: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        self.xy, self.cs, self.sv = (np.stack(self.col[j:j + 2]) for j in (0, 2, 4))
        self.dxy, self.dcs, self.dsv = (a[:, 1:] - a[:, :-1] for a in (self.xy, self.cs, self.sv))

    @property
    def n(self) -> int:
        return self.col[0].shape[1]


@dataclass
class _GoalGaps:
    """`HybridAStar._goal_gaps`: where an accepted plan's last sample can put the ego's body centre (route s
    relative to the start's rear axle: x) in each time bracket k of the obstacle table [t_k, t_k+1].

    lo, hi: the range of x from the goal region [m]; lead: how far the centre's s can be ahead of the rear
    axle's there [m]; xg, gained: the rear axle's progress grid from its start and the projection jumps up to
    each grid point [m] (a progress p in (xg[q-1], xg[q]] needs a path >= p - gained[q]); path (K-1,): the
    longest path of the rear axle by the bracket's end [m]; iv_lo, iv_hi (K-1, m): the forbidden open intervals
    of x, sorted by start (+inf/-inf: unused); first (K-1,): the lowest x >= lo outside them; free (K-1,): some
    x in [first, hi] may be reachable by then.
    """

    lo: float
    hi: float
    lead: float
    xg: np.ndarray
    gained: np.ndarray
    path: np.ndarray
    iv_lo: np.ndarray
    iv_hi: np.ndarray
    first: np.ndarray
    free: np.ndarray

    def need(self, x: float) -> float:
        """The least path [m] of the rear axle that lets the centre reach x at the end (a lower bound)."""
        p = x - self.lead
        q = int(np.clip(np.searchsorted(self.xg, p, side="left"), 1, len(self.xg) - 1))
        return float(p - self.gained[q])


@dataclass
class _Search:
    """Per-plan state shared by the search helpers."""

    obs: _ObstacleTable
    t0: float
    s_start: float
    start_lane: int
    start_blo: float
    d_goal: float
    v_des: float
    v_hi: float
    v_follow: float
    t_max: float
    deadline: float  # wall-clock deadline [perf_counter s]; inf without a time cap
    work_budget: int
    work: int = 0  # checked candidate samples so far (deterministic budget)
    step_est: float = 0.0  # running estimate of one search step (a batch or a shot) [s], to stop before the deadline
    # node storage (lists are faster than numpy for append-heavy use)
    nx: list = field(default_factory=list)
    ny: list = field(default_factory=list)
    npsi: list = field(default_factory=list)
    nv: list = field(default_factory=list)
    nt: list = field(default_factory=list)
    ns: list = field(default_factory=list)
    nd: list = field(default_factory=list)
    ng: list = field(default_factory=list)
    nk: list = field(default_factory=list)
    parent: list = field(default_factory=list)


class HybridAStar:
    """Time-dependent hybrid A* lane-change planner (see the module docstring).

    Args:
        corridor: the route's road (build once per route).
        params: ego vehicle parameters (`tprl_sumo.planning.vehicle.VehicleParams` or any object with the
            same attribute names).
        config: planner settings.
    """

    _SHOT_CHUNKS = (1, 1 << 30)  # candidates of an analytic shot checked per round, cheapest first

    def __init__(self, corridor: Corridor, params: VehicleParams | None = None,
                 config: PlannerConfig | None = None) -> None:
        self.corridor = corridor
        self.params = params if params is not None else VehicleParams()
        self.config = config if config is not None else PlannerConfig()
        p, cfg = self.params, self.config
        rear_oh = getattr(p, "rear_overhang", None)
        self._rear_oh = float((p.length - p.wheelbase) / 2.0 if rear_oh is None else rear_oh)
        n = cfg.n_circles
        seg = p.length / n
        self._circ_lon = -self._rear_oh + seg * (np.arange(n) + 0.5)  # body-frame x of circle centres [m]
        self._radius = math.hypot(seg / 2.0, p.width / 2.0)
        self._centre_lon = p.length / 2.0 - self._rear_oh
        self._kmax = math.tan(p.max_steer) / p.wheelbase * cfg.curvature_limit_factor
        self._accel = min(cfg.accel, p.max_accel)
        self._decel = min(cfg.decel, p.max_decel)
        # ---- primitive table in the body frame (rear axle at the origin, heading +x)
        # the table's step must resolve the smallest curvature offset as on the model cars (0.15 1/m over 3.6
        # steps); a larger car's lane changes bend less, so its table gets more entries (model cars: unchanged)
        n_tab = cfg.curvature_table
        offs = [abs(k) for k in cfg.curvature_offsets if k != 0.0]
        if offs and 2.0 * self._kmax / (n_tab - 1) > min(offs) / 3.0:
            n_tab = int(math.ceil(2.0 * self._kmax / (min(offs) / 3.6))) + 1
            n_tab += 1 - n_tab % 2  # odd: 0 is an entry
        self._ktab = np.linspace(-self._kmax, self._kmax, n_tab)
        m = cfg.primitive_samples
        self._u = cfg.primitive_length * np.arange(1, m + 1) / m  # arc length of each sample [m]
        k = self._ktab[:, None]
        u = self._u[None, :]
        th = k * u
        small = np.abs(k) < 1e-9
        ksafe = np.where(small, 1.0, k)
        bx = np.where(small, u, np.sin(th) / ksafe)
        by = np.where(small, 0.0, (1.0 - np.cos(th)) / ksafe)
        self._pb = np.stack([bx, by, th], axis=-1)  # (n_tab, m, 3)
        cl = self._circ_lon[None, None, :]
        self._cb = np.stack([bx[..., None] + np.cos(th)[..., None] * cl,
                             by[..., None] + np.sin(th)[..., None] * cl], axis=-1)  # (n_tab, m, C, 2)
        # flat copies for the expansion (row gathers of a few table entries are cheap)
        self._cbx = np.ascontiguousarray(self._cb[..., 0].reshape(len(self._ktab), -1))  # (n_tab, m*C)
        self._cby = np.ascontiguousarray(self._cb[..., 1].reshape(len(self._ktab), -1))
        self._pbx_end = self._pb[:, -1, 0].copy()
        self._pby_end = self._pb[:, -1, 1].copy()
        self._th_end = self._pb[:, -1, 2].tolist()
        self._ktab_list = self._ktab.tolist()
        self._offsets = np.asarray(cfg.curvature_offsets, dtype=float)[None, :]
        self._kstep = float(self._ktab[1] - self._ktab[0])
        self._u_frac = self._u / cfg.primitive_length
        # expected progress of each checked point along the path [m] (for projection hints)
        self._along = self._u[:, None] + self._circ_lon[None, :]  # (m, C)
        self._along_flat = self._along.ravel()
        self._cell = cfg.xy_cell
        self._blend_cache: dict[int, FloatArray] = {}
        self._tau_cache: dict[int, FloatArray] = {}
        self._hbin = 2.0 * math.pi / cfg.heading_bins
        self._jump_cache: FloatArray | None = None

    # ------------------------------------------------------------------------------------------ public API
    def plan(
        self,
        start_state: np.ndarray,
        t0: float,
        target_lane: int,
        obstacles: list[ObstaclePrediction],
        leader_speed: float | None = None,
        desired_speed: float = 0.556,
        s_hint: float | None = None,
    ) -> PlanResult:
        """Plan a lane change from `start_state` [x, y, psi, v] (rear axle) at time `t0` [s] into `target_lane`.

        `obstacles`: predicted motion of the other vehicles (include the leader). `leader_speed` [m/s]: speed of
        the vehicle ahead in the ego's lane (None if there is none): the slow speed profiles track it.
        `desired_speed` [m/s]: cruise speed; the plan never exceeds max(desired_speed, start speed) nor the
        vehicle's max_speed. `s_hint` [m]: route arc length near the ego's rear axle (within +-1 m); pass it on
        routes that drive the same road twice (the crossroad lap), where a global projection is ambiguous.
        Never raises for an infeasible request: returns ok=False with the reason.
        """
        res = self._plan(start_state, t0, target_lane, obstacles, leader_speed, desired_speed, s_hint)
        res.start_state = np.asarray(start_state, dtype=float)[:4].copy()
        res.t0 = float(t0)
        return res

    def _plan(
        self,
        start_state: np.ndarray,
        t0: float,
        target_lane: int,
        obstacles: list[ObstaclePrediction],
        leader_speed: float | None = None,
        desired_speed: float = 0.556,
        s_hint: float | None = None,
    ) -> PlanResult:
        clock0 = time.perf_counter()
        cfg, cor = self.config, self.corridor
        if not (0 <= int(target_lane) < cor.n_lanes):
            return PlanResult(False, Refusal.NO_LANE, plan_ms=self._ms(clock0),
                              detail=f"target_lane={target_lane!r}, road has lanes 0..{cor.n_lanes - 1}")
        S, (x0, y0, psi0, v0, s0, d0) = self._setup(start_state, t0, target_lane, obstacles, leader_speed,
                                                    desired_speed, s_hint, clock0)
        # ---- start state checks
        circ0 = self._circles_world(x0, y0, psi0)  # (C, 2)
        w = 0.4 * cor.net_scale
        cs, cd = cor.project_near(circ0[:, 0], circ0[:, 1], s0 + self._circ_lon, w, w)
        if not np.all(cor.inside(cs, cd, self._radius, 0.0)):
            return PlanResult(False, Refusal.OFF_ROAD, plan_ms=self._ms(clock0),
                              detail=f"start footprint outside d in [{cor.d_min}, {cor.d_max}] (d={d0:.3f})")
        ok0 = self._dynamic_ok(S, circ0[None, None], cs[None, None, self._mid],
                               (cd.min() - self._radius) * np.ones((1, 1)), (cd.max() + self._radius) * np.ones((1, 1)),
                               np.full((1, 1), t0), np.full((1, 1), v0))
        if not bool(ok0[0]):
            return PlanResult(False, Refusal.UNSAFE, plan_ms=self._ms(clock0),
                              detail="start state collides with or is too close to another vehicle")
        # ---- necessary conditions: a refusal proven before the search (no work spent)
        if cfg.prove_refusals:
            proof = self._refutation(S, int(target_lane), v0)
            if proof is not None:
                return PlanResult(False, Refusal.NO_PATH, plan_ms=self._ms(clock0), detail=proof[1],
                                  refuted_by=proof[0])
        # ---- search
        res = self._search(S, x0, y0, psi0, v0, s0, d0, clock0)
        res.work = S.work  # the start checks above are not counted: only the search spends the budget
        return res

    def _setup(self, start_state: np.ndarray, t0: float, target_lane: int, obstacles: list[ObstaclePrediction],
               leader_speed: float | None, desired_speed: float, s_hint: float | None,
               clock0: float) -> tuple[_Search, tuple[float, ...]]:
        """The per-plan state: the start's route coordinates, the speeds and the obstacle table."""
        cfg, cor = self.config, self.corridor
        x0, y0, psi0, v0 = (float(a) for a in np.asarray(start_state, dtype=float)[:4])
        v0 = max(v0, 0.0)
        if s_hint is None:
            s0a, d0a, _ = cor.project(np.array([x0]), np.array([y0]), np.array([psi0]))
        else:
            s0a, d0a = cor.project_near(np.array([x0]), np.array([y0]), np.array([float(s_hint)]), cor.net_scale,
                                        cor.net_scale)
        s0, d0 = float(s0a[0]), float(d0a[0])
        start_lane = int(cor.lane_index(d0))
        v_des = float(min(max(desired_speed, cfg.min_speed), self.params.max_speed))
        v_hi = float(min(max(v_des, v0), self.params.max_speed))
        v_follow = float(leader_speed) if leader_speed is not None else 0.5 * v_des
        v_follow = float(np.clip(v_follow, cfg.min_speed, v_hi))
        obs = self._obstacle_table(obstacles, t0, x0, y0, s0, v_hi)
        S = _Search(obs=obs, t0=t0, s_start=s0, start_lane=start_lane,
                    start_blo=(start_lane - 0.5) * cor.lane_width, d_goal=cor.lane_centre_d(int(target_lane)),
                    v_des=v_des, v_hi=v_hi, v_follow=v_follow, t_max=t0 + cfg.horizon,
                    deadline=clock0 + cfg.time_budget_ms * 1e-3 if cfg.time_budget_ms is not None else math.inf,
                    work_budget=cfg.work_budget)
        return S, (x0, y0, psi0, v0, s0, d0)

    # ------------------------------------------------------------------------------------------ refutation
    def _refutation(self, S: _Search, target_lane: int, v0: float) -> tuple[str, str] | None:
        """(condition, explanation) of a failed necessary condition of every plan the search could accept, or
        None when all hold (then only the search can tell). Cheap: O(table rows x target-lane vehicles)."""
        g = self._goal_gaps(S, target_lane, v0)
        if g is None or g.free.any():
            return None
        cfg, s0 = self.config, S.s_start
        if g.hi < g.lo:
            return ("goal off road", f"the goal region (route s from {s0 + g.lo:.2f} m) lies beyond the road's end "
                                     f"({self.corridor.length:.2f} m)")
        return ("target lane gap",
                f"lane {target_lane} never has a gap of >= ego length + {cfg.front_min_gap + cfg.rear_min_gap:.2f} m "
                f"(+ the rear time gap) where the plan could end (body centre at route s {s0 + g.lo:.2f}.."
                f"{s0 + g.hi:.2f} m, reachable in time) within the {cfg.horizon:g} s horizon")

    def _goal_gaps(self, S: _Search, target_lane: int, v0: float) -> _GoalGaps | None:
        """Where the last checked sample of an accepted plan can lie, against the target lane's vehicles.

        Every accepted plan ends (its last checked sample: a goal node's last primitive sample or a shot's last
        point, at a time t_f in (t0, t0 + horizon]) with the rear axle in the goal region (the start's route s +
        [goal_s_min, goal_s_max]) on the target lane centre (|d - d_goal| <= goal_d_tol, heading error <=
        goal_heading_tol). There the footprint's lateral band overlaps the target lane's band (by ~0.2 m), so
        `_dynamic_ok` applies the gap rules to every vehicle in that band (row k of the table in the time bracket
        [t_k, t_k+1]): a vehicle ahead needs a bumper gap >= front_min_gap (the time-gap and closing terms only
        add), one behind >= rear_min_gap + rear_time_gap * v_other (v_other >= the smaller of its two bracketing
        table speeds; the closing term only adds). So each vehicle forbids an open interval of the route s of the
        ego's body centre (the planner's gap s), in a whole bracket at least the intersection of its intervals at
        the bracket's two ends (the vehicle's s is linear in between).

        Where the centre can be at the end: (a) within [-0.1, 2.5 x rear-axle-to-centre + 0.1] m (`lead`) of the
        rear axle's route s (heading aligned with the lane; 2.5: the planner's largest lane-curvature projection
        ratio), the rear axle within 0.1 m of the goal region (the shots' smoothed reference) and, on an open
        road, not beyond its end; (b) the rear axle reachable by t_f: its path is at most v_max (t_f - t0) long
        (every primitive and shot is timed by arc length / mean speed, and no speed exceeds
        v_max = max(v_hi, v0, min_speed)), and a point's projected route s advances by at most its path length
        plus, at every polyline vertex it passes, the jump 2 d tan(|turn| / 2) of the nearest-segment
        projection on the inner side at a distance d <= the road's edge minus the circle radius (`_jump_cum`).
        If in no bracket a point of the range that is reachable by the bracket's end escapes the forbidden
        intervals, no plan the search could accept exists.

        None when the test does not apply (target lane = start lane; a loop too short for it).
        """
        cfg, cor, ob = self.config, self.corridor, S.obs
        if target_lane == S.start_lane:
            return None
        n_br = ob.K - 1
        lo = cfg.goal_s_min - 0.1 - 0.1
        hi = cfg.goal_s_max + 0.1 + 2.5 * self._centre_lon + 0.1
        if not cor.closed:
            hi = min(hi, cor.length - S.s_start)
            lo = max(lo, -S.s_start)
        lead = 2.5 * self._centre_lon + 0.1
        path = max(S.v_hi, v0, cfg.min_speed) * ob.dt * np.arange(1, n_br + 1) + 0.05  # (K-1,) [m]
        if hi < lo:
            none = np.zeros((n_br, 0))
            return _GoalGaps(lo, hi, lead, np.zeros(1), np.zeros(1), path, none, none, np.full(n_br, np.inf),
                             np.zeros(n_br, dtype=bool))
        # (b) the rear axle's progress p [m] from the start needs a path of at least need(p): on the grid of polyline
        # vertices j (at j * ds), for p in (xg[q-1], xg[q]]: p - gained[q], gained[q] = the jumps of the vertices
        # i0 - 1 .. j + 1 (one more on either side than passed: a jump lands d tan(turn / 2) off its vertex)
        jc = self._jump_cum()
        n_v = len(jc) - 1
        i0 = int(math.floor(S.s_start / cor.ds))
        n_grid = int(math.ceil((hi - lead + 0.2) / cor.ds)) + 2
        if cor.closed and i0 + n_grid + 2 > n_v:
            return None  # a loop shorter than the range (the jump table covers two laps)
        j = i0 + np.arange(max(n_grid, 2))
        xg = j * cor.ds - S.s_start  # xg[0] <= 0
        gained = jc[np.minimum(j + 2, n_v)] - jc[max(i0 - 1, 0)]
        # the least path that reaches any progress beyond xg[q - 1]: suffix minimum of the cells' left ends
        left = xg[:-1] - gained[1:]  # cell q = 1.. : infimum of need over (xg[q-1], xg[q]]
        suffix = np.minimum.accumulate(left[::-1])[::-1]
        # (a) against the target lane's vehicles, per bracket
        if ob.n:
            tgt_blo = (target_lane - 0.5) * cor.lane_width
            band = np.abs(ob.col[6][:-1] - tgt_blo) < 1e-6  # (K-1, n) in the target band at the bracket's row k
        if not ob.n or not band.any():
            iv_lo = iv_hi = np.zeros((n_br, 0))
            first = np.full(n_br, lo)
        else:
            s_k, step = ob.col[4][:-1], ob.dsv[0]
            if cor.closed:  # the vehicle's s relative to the start's, shortest on the loop, at row k
                rel_k = np.mod(s_k - S.s_start + 0.5 * cor.length, cor.length) - 0.5 * cor.length
            else:
                rel_k = s_k - S.s_start
            rel_k1 = rel_k + step
            half = 0.5 * self.params.length + ob.hx[None, :]
            v_low = np.minimum(ob.col[5][:-1], ob.col[5][1:])
            behind = np.maximum(half + cfg.rear_min_gap + cfg.rear_time_gap * v_low, 0.0)  # needed if the ego leads
            ahead = half + cfg.front_min_gap  # needed if the vehicle leads
            if cor.closed:
                # gap() is the shortest signed distance: one interval per vehicle holds while it cannot wrap
                # around the loop into the range from the other side
                wrap = np.maximum(ahead, behind) + np.abs(step) >= 0.5 * cor.length - max(abs(lo), abs(hi))
                if np.any(band & wrap):
                    return None
            # the centre x (relative s) is forbidden where -behind < rel - x < ahead, i.e. x in (rel - ahead,
            # rel + behind), during the whole bracket: (max(rel) - ahead, min(rel) + behind), shrunk by 1e-6 m
            iv_lo = np.where(band, np.maximum(rel_k, rel_k1) - ahead + 1e-6, np.inf)
            iv_hi = np.where(band, np.minimum(rel_k, rel_k1) + behind - 1e-6, -np.inf)
            order = np.argsort(iv_lo, axis=1)
            iv_lo = np.take_along_axis(iv_lo, order, axis=1)
            iv_hi = np.take_along_axis(iv_hi, order, axis=1)
            # covered from lo up to the running maximum of the upper ends; the first uncovered point is where the
            # next interval starts at or beyond it (touching counts as uncovered: the intervals are open)
            cover = np.maximum.accumulate(np.concatenate([np.full((n_br, 1), lo), iv_hi], axis=1), axis=1)
            starts = np.concatenate([iv_lo, np.full((n_br, 1), np.inf)], axis=1)
            at = np.argmax(starts >= cover, axis=1)
            first = cover[np.arange(n_br), at]
        # the least path to a rear-axle progress that lets the centre reach the first uncovered point (or beyond)
        xf = first - lead
        q = np.clip(np.searchsorted(xg, xf, side="left"), 1, len(xg) - 1)
        need = np.minimum(xf - gained[q], np.append(suffix, np.inf)[q])
        free = (first <= hi) & (need <= path)
        return _GoalGaps(lo, hi, lead, xg, gained, path, iv_lo, iv_hi, first, free)

    def _jump_cum(self) -> FloatArray:
        """Cumulative projection jumps [m] over the corridor's polyline vertices (vertex i at s = i * ds): entry i
        sums the vertices before i. On a loop it covers two laps (2 n + 1 entries). Cached per planner."""
        jc = self._jump_cache
        if jc is None:
            cor = self.corridor
            u = cor._u
            if cor.closed:
                prev = np.roll(u, 1, axis=0)
            else:
                prev = np.vstack([u[:1], u[:-1]])  # no turn at the first vertex
            turn = np.arctan2(prev[:, 0] * u[:, 1] - prev[:, 1] * u[:, 0], np.sum(prev * u, axis=1))
            # the rear axle stays within 2 mm of the rear circle's centre, whose circle is inside the road
            inner = np.where(turn > 0, cor.d_max - self._radius, -(cor.d_min + self._radius)) + 0.01
            jump = 2.0 * np.abs(np.tan(0.5 * turn)) * np.maximum(inner, 0.0) + 1e-9
            if cor.closed:
                jump = np.concatenate([jump, jump])
            jc = self._jump_cache = np.concatenate([[0.0], np.cumsum(jump)])
        return jc

    # ------------------------------------------------------------------------------------------ helpers
    @property
    def _mid(self) -> int:
        return self.config.n_circles // 2

    @staticmethod
    def _ms(clock0: float) -> float:
        return (time.perf_counter() - clock0) * 1e3

    def _circles_world(self, x: float, y: float, psi: float) -> FloatArray:
        c, s = math.cos(psi), math.sin(psi)
        return np.stack([x + c * self._circ_lon, y + s * self._circ_lon], axis=-1)

    def _obstacle_table(self, obstacles: list[ObstaclePrediction], t0: float, x0: float, y0: float, s0: float,
                        v_hi: float) -> _ObstacleTable:
        """Resample the predictions on a uniform time grid and drop vehicles the ego cannot reach.

        Per vehicle only the relevance filter and a few `np.interp` run in Python; everything derived (route
        speed, lane band, heading agreement) is computed for all vehicles at once on (K, n) arrays.
        """
        cfg, cor = self.config, self.corridor
        dt = cfg.obstacle_dt
        K = int(math.ceil(cfg.horizon / dt)) + 3
        tg = t0 + dt * np.arange(K)
        reach_extra = self.params.length + 2.5  # ego front + obstacle half diagonal + largest gap rule [m]
        t_end = t0 + cfg.horizon
        # predictions along the route on one shared time grid (predict_along_frame's) are resampled all at once,
        # with the same arithmetic as one at a time (np.interp's formula, see _interp_rows); others one by one
        groups: dict[tuple, list[int]] = {}
        single: list[int] = []
        for i, ob in enumerate(obstacles):
            if ob.s is not None and len(ob.times) > 1:
                groups.setdefault((len(ob.times), float(ob.times[0]), float(ob.times[-1])), []).append(i)
            else:
                single.append(i)
        grouped: list[tuple[list[int], FloatArray]] = []
        for members in groups.values():
            times = obstacles[members[0]].times
            same = [i for i in members if np.array_equal(obstacles[i].times, times)]
            single += [i for i in members if i not in same]
            sel, rows = self._tracks_along([obstacles[i] for i in same], times, tg, t0, x0, y0, s0, v_hi,
                                           reach_extra, t_end)
            grouped.append(([same[q] for q in sel], rows))
        if not single and len(grouped) == 1:  # the usual case: the columns straight from the group's rows
            kept_ids, rows = grouped[0]
            m = len(kept_ids)
            cols5 = [np.ascontiguousarray(rows[j * m:(j + 1) * m].T) for j in range(5)]  # (K, m) each
            al = [True] * m
            hx = [0.5 * obstacles[i].length for i in kept_ids]
            hy = [0.5 * obstacles[i].width for i in kept_ids]
        else:
            tracks: list[tuple | None] = [None] * len(obstacles)
            for i in single:
                tracks[i] = self._track(obstacles[i], tg, t0, x0, y0, s0, v_hi, reach_extra, t_end)
            for kept_ids, rows in grouped:
                m = len(kept_ids)
                for r, i in enumerate(kept_ids):
                    tracks[i] = (*(rows[j * m + r] for j in range(5)), True, 0.5 * obstacles[i].length,
                                 0.5 * obstacles[i].width)
            kept = [tr for tr in tracks if tr is not None]
            m = len(kept)
            cols5 = [np.stack([tr[j] for tr in kept], axis=1) if kept else np.zeros((K, 0)) for j in range(5)]
            al = [tr[5] for tr in kept]
            hx = [tr[6] for tr in kept]
            hy = [tr[7] for tr in kept]
        hxa, hya = np.asarray(hx), np.asarray(hy)
        ego_r = abs(self._circ_lon[-1] - self._centre_lon) + self._radius + cfg.safety_margin
        if not m:
            return _ObstacleTable(t0, dt, K, [np.zeros((K, 0)) for _ in range(8)], hxa, hya, np.zeros(0))
        x, y, psi, s_raw, d_g = cols5  # (K, n)
        if cor.closed:  # unwrap s along time (period = lap length)
            jump = np.diff(s_raw, axis=0)
            jump -= cor.length * np.round(jump / cor.length)
            s_un = np.concatenate([s_raw[:1], s_raw[:1] + np.cumsum(jump, axis=0)], axis=0)
        else:
            s_un = s_raw
        inv_dt = 1.0 / dt
        v_g = np.diff(s_un, axis=0, append=2.0 * s_un[-1:] - s_un[-2:-1]) * inv_dt
        speed = np.hypot(np.diff(x, axis=0, append=2.0 * x[-1:] - x[-2:-1]),
                         np.diff(y, axis=0, append=2.0 * y[-1:] - y[-2:-1])) * inv_dt
        head_err = np.abs(np.remainder(psi - cor.ref_heading(s_un) + np.pi, _TWO_PI) - np.pi)
        along = np.asarray(al)[None, :] & (head_err < 0.8) & (d_g > cor.d_min - 0.2) & (d_g < cor.d_max + 0.2)
        lane = np.minimum(np.maximum(np.floor(d_g * (1.0 / cor.lane_width) + 0.5), 0.0), cor.n_lanes - 1)
        blo = np.where(along, lane * cor.lane_width - 0.5 * cor.lane_width, 1e6)
        col = [np.ascontiguousarray(a) for a in (x, y, np.cos(psi), np.sin(psi), s_un, v_g, blo, speed)]
        # bodies cannot touch beyond: ego centre-to-farthest-circle + radius + margin + obstacle half diagonal
        return _ObstacleTable(t0, dt, K, col, hxa, hya, ego_r + np.hypot(hxa, hya) + 1e-3)

    def _track(self, ob: ObstaclePrediction, tg: np.ndarray, t0: float, x0: float, y0: float, s0: float,
               v_hi: float, reach_extra: float, t_end: float) -> tuple | None:
        """One vehicle's table columns (x, y, psi, s, d on the grid `tg`, aligned, half length, half width), or None
        when the ego cannot reach it."""
        cfg, cor = self.config, self.corridor
        n_raw = len(ob.times)
        # cheap reject on the raw samples (+ the distance it may cover between / after them)
        if n_raw > 1:
            step = np.hypot(*np.diff(ob.xy, axis=0).T)
            slack = float(step.max()) + float(np.hypot(*ob._vel_end)) * max(t_end - ob.times[-1], 0.0)
        else:
            slack = 0.0
        if float(np.hypot(ob.xy[:, 0] - x0, ob.xy[:, 1] - y0).min()) - slack > v_hi * cfg.horizon + reach_extra:
            return None
        if ob.s is not None and n_raw > 1:
            # along the route: relevant only if it comes near the ego's reachable s interval at some time
            slope = (ob.s[-1] - ob.s[-2]) / (ob.times[-1] - ob.times[-2])
            tt = np.append(ob.times, max(t_end, ob.times[-1]))
            sr = np.append(ob.s, ob.s[-1] + slope * max(t_end - ob.times[-1], 0.0))
            keep_t = (tt >= t0 - 1.0) & (tt <= t_end + 1.0)
            rel = np.asarray(cor.gap(s0, sr[keep_t]))
            ahead = np.minimum(v_hi * np.maximum(tt[keep_t] - t0, 0.0), cfg.goal_s_max) + reach_extra
            max_jump = float(np.abs(np.diff(sr)).max())
            if not np.any((rel > -reach_extra - max_jump) & (rel < ahead + max_jump)):
                return None
        xy, psi = ob.pose_at(tg)
        if ob.s is not None and n_raw > 1:
            slope = (ob.s[-1] - ob.s[-2]) / (ob.times[-1] - ob.times[-2])
            s_raw = np.interp(tg, ob.times, ob.s) + slope * np.maximum(tg - ob.times[-1], 0.0)
            assert ob.d is not None  # given with s (ObstaclePrediction checks both)
            d_g = np.interp(tg, ob.times, ob.d)
            aligned = True
        else:
            s_raw, d_g, aligned_arr = self._project_track(xy, psi, s0)
            aligned = bool(aligned_arr[0])
        return xy[:, 0], xy[:, 1], psi, s_raw, d_g, aligned, 0.5 * ob.length, 0.5 * ob.width

    def _tracks_along(self, obs: list[ObstaclePrediction], times: np.ndarray, tg: np.ndarray, t0: float, x0: float,
                      y0: float, s0: float, v_hi: float, reach_extra: float,
                      t_end: float) -> tuple[list[int], FloatArray]:
        """`_track` of vehicles that all have route coordinates and the same prediction times (>= 2), vectorised
        over the vehicles with the same arithmetic element by element: the indices of the kept ones (m) and their
        x, y, psi, s, d on the grid `tg`, stacked by quantity (5 m, K)."""
        cfg, cor = self.config, self.corridor
        xy = np.stack([ob.xy for ob in obs])  # (M, T, 2)
        s_p = np.stack([ob.s for ob in obs])  # type: ignore[misc]  # (M, T); s and d are set for these
        tail = max(t_end - times[-1], 0.0)
        vel = np.stack([ob._vel_end for ob in obs])
        dxy = np.diff(xy, axis=1)
        slack = np.hypot(dxy[..., 0], dxy[..., 1]).max(axis=1) + np.hypot(vel[:, 0], vel[:, 1]) * tail
        near = np.hypot(xy[..., 0] - x0, xy[..., 1] - y0).min(axis=1) - slack <= v_hi * cfg.horizon + reach_extra
        slope = (s_p[:, -1] - s_p[:, -2]) / (times[-1] - times[-2])  # (M,)
        tt = np.append(times, max(t_end, times[-1]))
        sr = np.concatenate([s_p, (s_p[:, -1] + slope * tail)[:, None]], axis=1)
        keep_t = (tt >= t0 - 1.0) & (tt <= t_end + 1.0)
        rel = np.asarray(cor.gap(s0, sr[:, keep_t]))
        ahead = np.minimum(v_hi * np.maximum(tt[keep_t] - t0, 0.0), cfg.goal_s_max) + reach_extra
        max_jump = np.abs(np.diff(sr, axis=1)).max(axis=1)[:, None]
        near &= np.any((rel > -reach_extra - max_jump) & (rel < ahead + max_jump), axis=1)
        sel = np.flatnonzero(near)
        if not len(sel):
            return [], np.zeros((0, len(tg)))
        late = np.maximum(tg - times[-1], 0.0)
        m = len(sel)
        rows = _interp_rows(tg, times, np.concatenate([
            xy[sel, :, 0], xy[sel, :, 1], np.stack([obs[i]._psi_un for i in sel]), s_p[sel],
            np.stack([obs[i].d for i in sel])]))  # type: ignore[misc]  # (5 m, K)
        rows[:m] += vel[sel, 0:1] * late
        rows[m:2 * m] += vel[sel, 1:2] * late
        rows[3 * m:4 * m] += slope[sel, None] * late
        return sel.tolist(), rows

    def _project_track(self, xy: FloatArray, psi: FloatArray, s_ego: float) -> tuple[FloatArray, FloatArray,
                                                                                     np.ndarray]:
        """Route coordinates of a predicted track given only in Cartesian form.

        The first pose is projected globally onto direction-compatible segments, choosing among equally close
        branches (a lap that drives the same road twice) the one nearest to the ego's s; the rest follow with
        windows around the travelled distance.
        """
        cor = self.corridor
        s_a, d_a, al = cor.project(xy[:1, 0], xy[:1, 1], psi[:1])
        # alternative branches: segments as close as the best one
        seg_head = np.arctan2(cor._u[:, 1], cor._u[:, 0])
        rx = xy[0, 0] - cor._a[:, 0]
        ry = xy[0, 1] - cor._a[:, 1]
        t = np.clip(rx * cor._u[:, 0] + ry * cor._u[:, 1], 0.0, cor._seg_len)
        dist = np.hypot(rx - t * cor._u[:, 0], ry - t * cor._u[:, 1])
        ok = np.abs(np.angle(np.exp(1j * (psi[0] - seg_head)))) < 1.0
        if ok.any():
            best = dist[ok].min()
            cand = np.nonzero(ok & (dist < best + 0.05))[0]
            s_c = (cand + t[cand] / cor._seg_len[cand]) * cor.ds
            s_first = float(s_c[np.argmin(np.abs(cor.gap(s_ego, s_c)))])
        else:
            s_first = float(s_a[0])
        step = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1]))
        travelled = np.concatenate([[0.0], np.cumsum(step)])
        sub = np.unique(np.concatenate([np.arange(0, len(xy), 5), [len(xy) - 1]]))
        D = float(travelled[-1])
        s_sub, d_sub = cor.project_near(xy[sub, 0], xy[sub, 1], s_first + travelled[sub],
                                        back=0.5 * cor.net_scale + 0.4 * D,
                                        ahead=0.5 * cor.net_scale + 0.8 * D)
        s_sub = np.unwrap(s_sub, period=cor.length) if cor.closed else s_sub
        idx = np.arange(len(xy))
        s_out = np.interp(idx, sub, s_sub)
        d_out = np.interp(idx, sub, d_sub)
        return s_out, d_out, np.full(len(xy), bool(al[0]))

    def _dynamic_ok(self, S: _Search, circ: FloatArray, cs: FloatArray, lo: FloatArray, hi: FloatArray,
                    times: FloatArray, v: FloatArray) -> np.ndarray:
        """Time-dependent checks of sampled ego poses; returns a bool array of the leading shape.

        circ (..., m, C, 2) covering-circle centres; cs (..., m) body-centre route s; lo, hi (..., m) lateral band
        of the footprint [m]; times (..., m) [s] (increasing along the last axis); v (..., m) ego speed [m/s].
        All broadcast against each other. A candidate is rejected if any sample collides with any obstacle box
        (+ safety margin) or breaks a gap rule. Each obstacle box is stretched along its heading by half the
        distance it covers between two ego samples, so fast vehicles cannot slip between samples. Only the
        (sample, obstacle) pairs that pass a cheap distance / lane-band filter are evaluated in detail.
        """
        ob = S.obs
        if ob.n == 0:
            return np.ones(np.broadcast_shapes(circ.shape[:-3], cs.shape[:-1], times.shape[:-1]), dtype=bool)
        cfg, cor = self.config, self.corridor
        col = ob.col
        f = (times - ob.t0) * (1.0 / ob.dt)
        k = np.minimum(f.astype(np.int64), ob.K - 2)
        w = (f - k)[..., None]
        # table rows k and k + 1 interpolated by w: row k + (row k+1 - row k) * w, per column (..., m, n)
        oxy = ob.xy.take(k, axis=1) + ob.dxy.take(k, axis=1) * w
        ox, oy = oxy[0], oxy[1]
        # half the time between this sample and its neighbours [s]
        if times.shape[-1] > 1:
            gap_t = np.diff(times, axis=-1)
            half_dt = 0.5 * np.maximum(np.concatenate([gap_t[..., :1], gap_t], axis=-1),
                                       np.concatenate([gap_t, gap_t[..., -1:]], axis=-1))
        else:
            half_dt = np.full(times.shape, 0.05)
        stretch = col[7].take(k, axis=0) * half_dt[..., None]  # (..., m, n)
        mid = circ[..., self._mid, :]
        ddx = mid[..., 0][..., None] - ox
        ddy = mid[..., 1][..., None] - oy
        reach = ob.reach + stretch
        near = ddx * ddx + ddy * ddy < reach * reach  # (..., m, n) full shape
        full = near.shape
        bad = np.zeros(full[:-1], dtype=bool)
        # --- gap rules along the route (only vehicles that drive along it), where the lane bands overlap; evaluated
        # on the full (..., m, n) shape (elementwise the same arithmetic as on the overlapping pairs only)
        blo = col[6].take(k, axis=0)
        over = (lo[..., None] < blo + cor.lane_width) & (hi[..., None] > blo)
        if over.any():
            osv = ob.sv.take(k, axis=1) + ob.dsv.take(k, axis=1) * w
            o_s, vo = osv[0], osv[1]
            ds = cor.gap(cs[..., None], o_s)
            ve = v[..., None]
            half = 0.5 * self.params.length + ob.hx
            cf = np.maximum(ve - vo, 0.0)
            cr = np.maximum(vo - ve, 0.0)
            inv2b = 0.5 / self._decel
            req_f = cfg.front_min_gap + cfg.front_time_gap * ve + cf * cf * inv2b
            req_r = cfg.rear_min_gap + cfg.rear_time_gap * vo + cr * cr * inv2b
            other_lane = np.abs(blo - S.start_blo) > 1e-6
            viol = over & np.where(ds >= 0.0, ds - half < req_f, other_lane & (-ds - half < req_r))
            bad |= viol.any(axis=-1)
            # a candidate already rejected needs no collision test (its verdict is the same either way)
            gone = np.asarray(bad.any(axis=-1))
            if gone.any():
                near &= ~gone[..., None, None]
        # --- covering circles vs oriented, motion-stretched boxes, for the near pairs only
        if near.any():
            idx = np.nonzero(near)
            ii = idx[:-1]
            o = idx[-1]
            cx = _gather(circ[..., 0], ii, full)  # (P, C)
            cy = _gather(circ[..., 1], ii, full)
            px = _gather(ox, idx, full)[:, None]
            py = _gather(oy, idx, full)[:, None]
            ka, wa = _gather(k, ii, full), _gather(w[..., 0], ii, full)
            pcs = (ob.cs[:, ka, o] + ob.dcs[:, ka, o] * wa)[:, :, None]
            pc, ps = pcs[0], pcs[1]
            dx = cx - px
            dy = cy - py
            qx = np.abs(dx * pc + dy * ps) - (ob.hx[o] + _gather(stretch, idx, full))[:, None]
            qy = np.abs(dy * pc - dx * ps) - ob.hy[o][:, None]
            sd = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0)
            hit = (sd < self._radius + cfg.safety_margin).any(axis=1)
            if hit.any():
                bad[tuple(i[hit] for i in ii)] = True
        # numpy types any(axis=...) as `np.bool | NDArray` (its stubs cannot see the ndim); `bad` is (..., m)
        # with the non-empty leading shape of every call here, so this is an array
        return ~bad.any(axis=-1)  # type: ignore[return-value]

    # ------------------------------------------------------------------------------------------ speed
    @staticmethod
    def _profiles(v0: float, profiles: list[tuple[float, ...]], arc: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Speed [m/s] and elapsed time [s] (G, P, n) along cumulative arc lengths `arc` (G, n) [m].

        A profile (a1, v1, sw_abs, sw_frac, a2, v2): constant acceleration a1 [m/s^2] from `v0` until v1 [m/s],
        then constant; from the arc length sw_abs + sw_frac * (path length) [m] on, acceleration a2 toward v2
        instead (sw_abs = inf: a single phase).
        """
        pr = np.asarray(profiles, dtype=float)
        a1, v1, sw_abs, sw_frac, a2, v2 = (pr[:, j][None, :, None] for j in range(6))
        L = arc[:, None, :]

        def phase(vs: FloatArray, a: FloatArray, vt: FloatArray, dl: FloatArray) -> FloatArray:
            v = np.sqrt(np.maximum(vs * vs + 2.0 * a * dl, 0.0))
            return np.where(a > 0, np.minimum(v, vt), np.maximum(v, vt))

        lsw = np.minimum(sw_abs, 1e9) + sw_frac * arc[:, None, -1:]
        v = phase(np.asarray(v0), a1, v1, np.minimum(L, lsw))
        if np.isfinite(pr[:, 2]).any():
            v_sw = phase(np.asarray(v0), a1, v1, lsw)
            v = np.where(L > lsw, phase(v_sw, a2, v2, np.maximum(L - lsw, 0.0)), v)
        dl = np.diff(arc, axis=-1)[:, None, :]
        dt = dl / np.maximum(0.5 * (v[..., 1:] + v[..., :-1]), 1e-6)
        t = np.zeros(v.shape)
        np.cumsum(dt, axis=-1, out=t[..., 1:])
        return v, t

    def _tau(self, n: int) -> FloatArray:
        out = self._tau_cache.get(n)
        if out is None:
            out = self._tau_cache[n] = np.linspace(0.0, 1.0, n)
        return out

    def _blend(self, n: int) -> FloatArray:
        """Smoothstep from 1 to 0 over n samples (cached)."""
        out = self._blend_cache.get(n)
        if out is None:
            tau = np.linspace(0.0, 1.0, n)
            out = 1.0 - quintic_step(tau)
            self._blend_cache[n] = out
        return out

    # ------------------------------------------------------------------------------------------ search
    def _key(self, x: float, y: float, psi: float, v: float) -> tuple[int, int, int, int]:
        return (int(math.floor(x / self._cell)), int(math.floor(y / self._cell)),
                int((psi % _TWO_PI) / self._hbin), int(round(v / self.config.speed_cell)))

    def _lane_kappa(self, s: float, d: float) -> float:
        """Curvature of the line at constant offset d [1/m]."""
        k = self.corridor.ref_scalar(s)[1]
        return k / max(1.0 - k * d, 0.2)

    def _s_rel(self, S: _Search, s: float) -> float:
        """Distance along the route from the start [m] (slightly behind the start -> negative on a loop)."""
        cor = self.corridor
        if cor.closed:
            r = (s - S.s_start) % cor.length
            return r - cor.length if r > cor.length - 1.0 else r
        return s - S.s_start

    def _heuristic(self, S: _Search, s: float, d: float, psi: float) -> float:
        cfg, cor = self.config, self.corridor
        th = cor.ref_scalar(s)[0]
        dd = abs(d - S.d_goal)
        lat_len = 0.5 * cfg.lane_change_length * math.sqrt(dd / cor.lane_width)
        rem = max(cfg.goal_s_min - self._s_rel(S, s), lat_len, 0.0)
        dpsi = abs(math.remainder(psi - th, _TWO_PI))
        return (rem / S.v_hi + cfg.w_lateral * dd / cor.lane_width + cfg.w_heading * dpsi) * cfg.heuristic_weight

    def _is_goal(self, S: _Search, s: float, d: float, psi: float) -> bool:
        cfg = self.config
        if abs(d - S.d_goal) > cfg.goal_d_tol:
            return False
        if abs(math.remainder(psi - self.corridor.ref_scalar(s)[0], _TWO_PI)) > cfg.goal_heading_tol:
            return False
        return cfg.goal_s_min <= self._s_rel(S, s) <= cfg.goal_s_max

    def _search(self, S: _Search, x0: float, y0: float, psi0: float, v0: float, s0: float, d0: float,
                clock0: float) -> PlanResult:
        cfg = self.config
        self._add_node(S, x0, y0, psi0, v0, S.t0, s0, d0, 0.0, self._lane_kappa(s0, d0), -1)
        open_heap: list[tuple[float, int]] = [(self._heuristic(S, s0, d0, psi0), 0)]
        best_g: dict[tuple[int, int, int, int], float] = {self._key(x0, y0, psi0, v0): 0.0}
        closed: set[tuple[int, int, int, int]] = set()
        expansions = 0
        shots = 0
        rounds = 0
        while open_heap:
            if self._out_of_budget(S, self._expand_work(cfg.batch)):
                return PlanResult(False, Refusal.TIMEOUT, expansions=expansions, plan_ms=self._ms(clock0), shots=shots,
                                  detail=f"{self._budget_text(S)} after {expansions} expansions")
            batch: list[int] = []
            while open_heap and len(batch) < cfg.batch:
                _, i = heapq.heappop(open_heap)
                key = self._key(S.nx[i], S.ny[i], S.npsi[i], S.nv[i])
                if key in closed:
                    continue
                closed.add(key)
                if i > 0 and self._is_goal(S, S.ns[i], S.nd[i], S.npsi[i]):
                    traj = self._reconstruct(S, i, None)
                    return PlanResult(True, "ok", traj, expansions, self._ms(clock0), shots)
                batch.append(i)
            if not batch:
                break
            if rounds % cfg.shot_every == 0:
                shots += 1
                tic = time.perf_counter()
                if batch[0] == 0:
                    shot = self._analytic_root(S)
                else:
                    S.work += self._shot_work(3, 0.0)
                    shot = self._analytic(S, batch[0], cfg.shot_length_factors[:3])
                if shot is not None:
                    traj = self._reconstruct(S, batch[0], shot)
                    return PlanResult(True, "ok", traj, expansions, self._ms(clock0), shots)
                if batch[0] != 0:
                    self._note_step(S, time.perf_counter() - tic)
                if self._out_of_budget(S, self._expand_work(len(batch))):
                    return PlanResult(False, Refusal.TIMEOUT, expansions=expansions, plan_ms=self._ms(clock0),
                                      shots=shots, detail=self._budget_text(S))
            rounds += 1
            expansions += len(batch)
            S.work += self._expand_work(len(batch))
            tic = time.perf_counter()
            children = self._expand(S, batch)
            self._note_step(S, time.perf_counter() - tic)
            for child in children:
                cx, cy, cpsi, cv, ct, cs, cd, cg, ck, parent = child
                ckey = self._key(cx, cy, cpsi, cv)
                if ckey in closed or best_g.get(ckey, math.inf) <= cg:
                    continue
                best_g[ckey] = cg
                j = self._add_node(S, cx, cy, cpsi, cv, ct, cs, cd, cg, ck, parent)
                heapq.heappush(open_heap, (cg + self._heuristic(S, cs, cd, cpsi), j))
            if len(S.nx) > cfg.max_nodes:
                break
        return PlanResult(False, Refusal.NO_PATH, expansions=expansions, plan_ms=self._ms(clock0), shots=shots,
                          detail="no collision-free lane change within the goal region and horizon")

    @staticmethod
    def _note_step(S: _Search, dt: float) -> None:
        S.step_est = max(dt, 0.8 * S.step_est + 0.2 * dt)

    def _expand_work(self, n_nodes: int) -> int:
        """Checked samples of expanding `n_nodes` nodes: curvatures x speeds x samples per primitive."""
        return n_nodes * len(self.config.curvature_offsets) * 3 * self.config.primitive_samples

    def _shot_work(self, n_lengths: int, delay: float) -> int:
        """Checked samples of an analytic shot with `n_lengths` lengths after `delay` [m] of lane keeping."""
        cfg = self.config
        n_prof = 7 if delay > 0 else 5
        span = delay + cfg.lane_change_length * max(cfg.shot_length_factors)
        return int(n_lengths * n_prof * math.ceil(span / cfg.shot_ds))

    @staticmethod
    def _out_of_budget(S: _Search, next_work: int) -> bool:
        """True when the next step (`next_work` samples) would exceed the work budget, or would probably end
        after the wall-clock deadline (only with a time cap)."""
        if S.work + next_work > S.work_budget:
            return True
        return S.deadline != math.inf and time.perf_counter() + 1.5 * S.step_est > S.deadline

    def _budget_text(self, S: _Search) -> str:
        if S.work + self._expand_work(1) > S.work_budget:
            return f"work budget {S.work_budget} samples spent ({S.work} used)"
        return f"time budget {self.config.time_budget_ms} ms spent"

    @staticmethod
    def _add_node(S: _Search, x: float, y: float, psi: float, v: float, t: float, s: float, d: float, g: float,
                  k: float, parent: int) -> int:
        S.nx.append(x)
        S.ny.append(y)
        S.npsi.append(psi)
        S.nv.append(v)
        S.nt.append(t)
        S.ns.append(s)
        S.nd.append(d)
        S.ng.append(g)
        S.nk.append(k)
        S.parent.append(parent)
        return len(S.nx) - 1

    def _expand(self, S: _Search, ids: list[int]) -> list[tuple]:
        """Children of the nodes `ids`: every (node, curvature, speed) primitive that passes all checks, tested in
        one numpy broadcast (batching several nodes amortises numpy's per-call overhead)."""
        cfg, cor = self.config, self.corridor
        B = len(ids)
        x = np.array([S.nx[i] for i in ids])
        y = np.array([S.ny[i] for i in ids])
        psi = np.array([S.npsi[i] for i in ids])
        v0 = np.array([S.nv[i] for i in ids])
        t = np.array([S.nt[i] for i in ids])
        s = np.array([S.ns[i] for i in ids])
        d = np.array([S.nd[i] for i in ids])
        ref = [cor.ref_scalar(S.ns[i]) for i in ids]
        th_ref = np.array([r[0] for r in ref])
        k_ref = np.array([r[1] for r in ref])
        k_lane = k_ref / np.maximum(1.0 - k_ref * d, 0.2)
        # primitives around the local lane curvature, snapped to the table
        ks = np.minimum(np.maximum(k_lane[:, None] + self._offsets, -self._kmax), self._kmax)
        sel = np.rint((ks + self._kmax) / self._kstep).astype(np.int64)  # (B, G)
        G = sel.shape[1]
        c = np.cos(psi)[:, None, None]
        sn = np.sin(psi)[:, None, None]
        cbx, cby = self._cbx[sel], self._cby[sel]  # (B, G, m*C)
        cx = x[:, None, None] + c * cbx - sn * cby
        cy = y[:, None, None] + sn * cbx + c * cby
        ebx, eby = self._pbx_end[sel], self._pby_end[sel]  # (B, G)
        ex = x[:, None] + c[..., 0] * ebx - sn[..., 0] * eby
        ey = y[:, None] + sn[..., 0] * ebx + c[..., 0] * eby
        # projection of every circle and of the end rear axle, hinted by the expected progress along the route
        dpsi = np.abs(np.remainder(psi - th_ref + np.pi, _TWO_PI) - np.pi)
        ratio = np.minimum(np.maximum(1.0 / np.maximum(1.0 - k_ref * d, 1e-3), 0.5), 2.5) * np.cos(
            np.minimum(dpsi, 1.2))
        hint_c = np.broadcast_to((s[:, None] + ratio[:, None] * self._along_flat)[:, None, :], cx.shape)
        hint_e = np.broadcast_to((s + ratio * cfg.primitive_length)[:, None], ex.shape)
        ps, pd = cor.project_near(np.concatenate([cx.ravel(), ex.ravel()]), np.concatenate([cy.ravel(), ey.ravel()]),
                                  np.concatenate([hint_c.ravel(), hint_e.ravel()]))
        n_c = cx.size
        m, C = cfg.primitive_samples, cfg.n_circles
        cd4 = pd[:n_c].reshape(B, G, m, C)
        cs4 = ps[:n_c].reshape(B, G, m, C)
        es, ed = ps[n_c:].reshape(B, G), pd[n_c:].reshape(B, G)
        r = self._radius
        lo = cd4.min(axis=-1) - r  # (B, G, m)
        hi = cd4.max(axis=-1) + r
        geo = (lo.min(axis=-1) >= cor.d_min + cfg.road_margin) & (hi.max(axis=-1) <= cor.d_max - cfg.road_margin)
        if cor.closed:
            rel = np.mod(es - S.s_start, cor.length)
            rel = np.where(rel > cor.length - 1.0, rel - cor.length, rel)
        else:
            geo &= (cs4.min(axis=(-1, -2)) >= 0.0) & (cs4.max(axis=(-1, -2)) <= cor.length)
            rel = es - S.s_start
        geo &= rel <= cfg.goal_s_max
        if not geo.any():
            return []
        # speed choices per node: accelerate, keep, brake (clipped to [max(min_speed, braking limit), v_hi])
        L = cfg.primitive_length
        v0sq = v0 * v0
        v_brake = np.sqrt(np.maximum(v0sq - 2.0 * self._decel * L, 0.0))
        v_lo = np.maximum(cfg.min_speed, v_brake)
        v_top = np.maximum(S.v_hi, v_lo)
        v1 = np.stack([np.sqrt(v0sq + 2.0 * self._accel * L), v0, v_brake], axis=1)
        v1 = np.minimum(np.maximum(v1, v_lo[:, None]), v_top[:, None])  # (B, V)
        vv = np.sqrt(np.maximum(v0sq[:, None, None] + (v1[..., None] ** 2 - v0sq[:, None, None]) * self._u_frac,
                                0.0))  # (B, V, m)
        tt = t[:, None, None] + 2.0 * self._u / np.maximum(v0[:, None, None] + vv, 1e-6)
        circ = np.stack([cx, cy], axis=-1).reshape(B, G, 1, m, C, 2)
        ok = self._dynamic_ok(S, circ, cs4[..., self._mid][:, :, None], lo[:, :, None], hi[:, :, None],
                              tt[:, None], vv[:, None])  # (B, G, V)
        ok &= geo[:, :, None] & (tt[:, None, :, -1] <= S.t_max)
        if not ok.any():
            return []
        out = []
        bi, gi, vi = np.nonzero(ok)
        t_end = tt[bi, vi, -1].tolist()
        v_end = v1[bi, vi].tolist()
        j_sel = sel[bi, gi].tolist()
        ex_l, ey_l = ex[bi, gi].tolist(), ey[bi, gi].tolist()
        es_l, ed_l = es[bi, gi].tolist(), ed[bi, gi].tolist()
        k_lane_l = k_lane.tolist()
        w_s, w_k, w_dk, v_des = cfg.w_speed, cfg.w_curvature, cfg.w_curvature_change, S.v_des
        for q, b in enumerate(bi.tolist()):
            i = ids[b]
            j = j_sel[q]
            kap = self._ktab_list[j]
            dt = t_end[q] - S.nt[i]
            vavg = L / max(dt, 1e-9)
            cost = dt * (1.0 + w_s * max(v_des - vavg, 0.0) / v_des)
            cost += w_k * abs(kap - k_lane_l[b]) * L + w_dk * abs(kap - S.nk[i])
            out.append((ex_l[q], ey_l[q], S.npsi[i] + self._th_end[j], v_end[q], t_end[q], es_l[q], ed_l[q],
                        S.ng[i] + cost, kap, i))
        return out

    # ------------------------------------------------------------------------------------------ analytic shot
    def _analytic_root(self, S: _Search) -> dict | None:
        """Analytic expansions from the start node: immediate lane changes of every length, then delayed ones
        (keep the lane for `shot_delays` metres first), tried in increasing delay until one is acceptable."""
        cfg = self.config
        n_all, n3 = len(cfg.shot_length_factors), len(cfg.shot_length_factors[:3])
        S.work += self._shot_work(n_all, 0.0)
        tic = time.perf_counter()
        shot = self._analytic(S, 0, cfg.shot_length_factors, 0.0)
        elapsed = time.perf_counter() - tic
        self._note_step(S, elapsed)
        if shot is not None:
            return shot
        rate = elapsed / self._shot_work(n_all, 0.0)  # [s per sample], for the optional wall-clock cap
        for delay in cfg.shot_delays:
            w = self._shot_work(n3, delay)
            if S.work + w > S.work_budget or time.perf_counter() + 1.5 * rate * w > S.deadline:
                return None
            S.work += w
            tic = time.perf_counter()
            shot = self._analytic(S, 0, cfg.shot_length_factors[:3], delay)
            elapsed = time.perf_counter() - tic
            rate = max(rate, elapsed / w)
            if shot is not None:
                return shot
        return None

    def _analytic(self, S: _Search, i: int, factors: tuple[float, ...], delay: float = 0.0) -> dict | None:
        """Quintic lateral profiles from node i onto the target lane centre; the best valid one or None.

        `factors`: shot lengths relative to the nominal one. `delay` > 0 [m]: first follow the node's current lane
        centre for that distance (a quintic that aligns the heading), then change lanes.
        """
        cfg, cor = self.config, self.corridor
        x, y, psi, v0, t, s0, d0 = S.nx[i], S.ny[i], S.npsi[i], S.nv[i], S.nt[i], S.ns[i], S.nd[i]
        th0, kr = cor.ref_scalar(s0)
        dpsi = math.remainder(psi - th0, _TWO_PI)
        one_m = 1.0 - kr * d0
        if abs(dpsi) > 1.0 or one_m <= 0.05:
            return None
        dd0 = one_m * math.tan(dpsi)
        kn = S.nk[i]
        cosd = math.cos(dpsi)
        ddd0 = -kr * dd0 * math.tan(dpsi) + one_m / cosd ** 2 * (kn * one_m / cosd - kr)
        d_keep = cor.lane_centre_d(int(cor.lane_index(d0))) if delay > 0 else d0
        delta = S.d_goal - d_keep
        L_nom = max(cfg.lane_change_length * math.sqrt(abs(delta) / cor.lane_width), cfg.shot_min_length)
        s_rel0 = self._s_rel(S, s0)
        lengths: list[float] = []
        for fac in factors:
            Lf = max(L_nom * fac, cfg.shot_min_length, cfg.goal_s_min - s_rel0 - delay)
            if s_rel0 + delay + Lf <= cfg.goal_s_max and all(abs(Lf - e) > 0.05 for e in lengths):
                lengths.append(Lf)
        if not lengths:
            return None
        Ls = np.asarray(lengths)  # (nL,)
        tot = Ls + delay
        n = max(int(math.ceil(tot.max() / cfg.shot_ds)), 8) + 1
        u = self._tau(n) * tot[:, None]  # (nL, n)
        if delay > 0:
            # keep-lane part: quintic (d0, dd0, ddd0) -> (d_keep, 0, 0) over `delay`, then a smooth shift
            D = delay
            c1, c2 = dd0, 0.5 * ddd0
            h = d_keep - (d0 + c1 * D + c2 * D * D)
            hp = -(c1 + 2 * c2 * D)
            hpp = -2 * c2
            k3 = (10 * h - 4 * hp * D + 0.5 * hpp * D * D) / D ** 3
            k4 = (-15 * h + 7 * hp * D - hpp * D * D) / D ** 4
            k5 = (6 * h - 3 * hp * D + 0.5 * hpp * D * D) / D ** 5
            uk = np.minimum(u, D)
            keep = d0 + uk * (c1 + uk * (c2 + uk * (k3 + uk * (k4 + uk * k5))))
            tau = np.maximum(u - D, 0.0) / Ls[:, None]
            dq = keep + delta * quintic_step(tau)
        else:
            # quintic d(u): d(0)=d0, d'(0)=dd0, d''(0)=ddd0, d(L)=d_goal, d'(L)=d''(L)=0
            Lc = Ls[:, None]
            c1, c2 = dd0, 0.5 * ddd0
            h = S.d_goal - (d0 + c1 * Lc + c2 * Lc ** 2)
            hp = -(c1 + 2 * c2 * Lc)
            hpp = -2 * c2
            c3 = (10 * h - 4 * hp * Lc + 0.5 * hpp * Lc ** 2) / Lc ** 3
            c4 = (-15 * h + 7 * hp * Lc - hpp * Lc ** 2) / Lc ** 4
            c5 = (6 * h - 3 * hp * Lc + 0.5 * hpp * Lc ** 2) / Lc ** 5
            dq = d0 + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5))))
        sq = s0 + u
        rxy, rth, rk = cor.ref_pose(sq)
        pts_x = rxy[..., 0] - np.sin(rth) * dq
        pts_y = rxy[..., 1] + np.cos(rth) * dq
        # the smoothed reference differs from the route by < 2 cm: blend that offset out along the shot
        x_r, y_r, th_r, _ = cor.ref_point_scalar(s0)
        blend = self._blend(n)
        pts_x = pts_x + blend * (x - (x_r - math.sin(th_r) * d0))
        pts_y = pts_y + blend * (y - (y_r + math.cos(th_r) * d0))
        sx, sy = np.diff(pts_x, axis=1), np.diff(pts_y, axis=1)
        dl = np.hypot(sx, sy)
        raw = np.arctan2(sy, sx)
        jump = np.diff(raw, axis=1)
        jump = np.remainder(jump + np.pi, _TWO_PI) - np.pi
        th0 = raw[:, :1] + _TWO_PI * np.round((psi - raw[:, :1]) / _TWO_PI)
        th = np.concatenate([th0, th0 + np.cumsum(jump, axis=1)], axis=1)
        kap = jump / np.maximum(0.5 * (dl[:, 1:] + dl[:, :-1]), 1e-9)
        k_first = (th[:, 0] - psi) / np.maximum(0.5 * dl[:, 0], 1e-9)
        geo = (np.abs(kap).max(axis=1) <= self._kmax) & (np.abs(k_first) <= 1.5 * self._kmax)
        if not geo.any():
            return None
        if not geo.all():
            gi = np.nonzero(geo)[0]
            Ls, pts_x, pts_y, dl, th, kap, sq, dq, rk = (a[gi] for a in (Ls, pts_x, pts_y, dl, th, kap, sq, dq, rk))
        G = len(Ls)
        heading = np.empty((G, n))
        heading[:, 0] = psi
        heading[:, 1:-1] = 0.5 * (th[:, 1:] + th[:, :-1])
        heading[:, -1] = th[:, -1]
        # footprint circles (points 1..n-1; point 0 is node i, already checked)
        cpsi, spsi = np.cos(heading[:, 1:, None]), np.sin(heading[:, 1:, None])
        cl = self._circ_lon
        circ = np.stack([pts_x[:, 1:, None] + cpsi * cl, pts_y[:, 1:, None] + spsi * cl], axis=-1)  # (G,n-1,C,2)
        ratio = np.minimum(np.maximum(1.0 / np.maximum(1.0 - rk[:, 1:] * dq[:, 1:], 1e-3), 0.5), 2.5)
        hint = sq[:, 1:, None] + ratio[..., None] * cl
        arc = np.concatenate([np.zeros((G, 1)), np.cumsum(dl, axis=1)], axis=1)  # (G, n)
        # speed profiles: cruise toward the desired speed, keep, slow to the follow speed (and re-accelerate half
        # way), slow further; with a delay also "wait slowly in the lane, then accelerate while changing"
        inf = math.inf
        acc, dec, v_des = self._accel, -self._decel, S.v_des
        vf = max(min(S.v_follow, v0), cfg.min_speed)
        vs = max(0.5 * min(S.v_follow, v0), cfg.min_speed)
        profiles = [(acc if v0 < v_des else dec, v_des, inf, 0.0, 0.0, 0.0)]
        if v0 >= cfg.min_speed:
            profiles.append((0.0, v0, inf, 0.0, 0.0, 0.0))
        profiles += [(dec, vf, inf, 0.0, 0.0, 0.0), (dec, vf, 0.0, 0.5, acc, v_des), (dec, vs, inf, 0.0, 0.0, 0.0)]
        if delay > 0:
            profiles += [(dec, vf, delay, 0.0, acc, v_des), (dec, cfg.min_speed, delay, 0.0, acc, v_des)]
        uniq: list[tuple[float, ...]] = []
        for q in profiles:
            if not any(_same_profile(q, e) for e in uniq):
                uniq.append(q)
        V, T = self._profiles(v0, uniq, arc)  # (G, P, n)
        T = T + t
        # selection cost (known before the checks): length off nominal + relative time lost against driving the
        # same distance at the desired speed
        t_ref = arc[:, -1:] / S.v_des  # (G, 1)
        loss = np.maximum(T[..., -1] - t, 0.0) / t_ref - 1.0
        cost = cfg.w_shot_length * np.abs(np.log(Ls / L_nom))[:, None] + cfg.w_shot_speed * loss
        cost = np.where(T[..., -1] <= S.t_max, cost, np.inf).ravel()
        # the result is the cheapest candidate (length, profile) that stays on the road and passes the
        # time-dependent checks (first in row-major order among equal costs). Candidates are checked in that order
        # in growing chunks, so a cheap acceptable one ends the shot early; a candidate's verdict does not depend
        # on the others checked with it, so the winner is the one checking all of them at once would pick.
        n_fin = int(np.count_nonzero(np.isfinite(cost)))
        if n_fin == 0:
            return None
        order = np.argsort(cost, kind="stable")[:n_fin]
        P = V.shape[1]
        road = np.zeros(G, dtype=np.int8)  # per length: 0 not projected yet, 1 on the road, -1 off it
        cs = np.empty(circ.shape[:-1])
        lo = np.empty((G, n - 1))
        hi = np.empty((G, n - 1))
        r = self._radius
        pos = 0
        for size in self._SHOT_CHUNKS:
            cand = order[pos:pos + size]
            pos += len(cand)
            if not len(cand):
                break
            rows = cand // P
            new = np.unique(rows[road[rows] == 0])
            if len(new):
                cs_n, cd_n = cor.project_near(circ[new, ..., 0], circ[new, ..., 1], hint[new])
                lo_n = cd_n.min(axis=-1) - r  # (g, n-1)
                hi_n = cd_n.max(axis=-1) + r
                on = ((lo_n.min(axis=1) >= cor.d_min + cfg.road_margin)
                      & (hi_n.max(axis=1) <= cor.d_max - cfg.road_margin))
                if not cor.closed:
                    on &= (cs_n.min(axis=(1, 2)) >= 0.0) & (cs_n.max(axis=(1, 2)) <= cor.length)
                road[new] = np.where(on, 1, -1)
                cs[new], lo[new], hi[new] = cs_n, lo_n, hi_n
            keep = road[rows] == 1
            if not keep.all():
                cand, rows = cand[keep], rows[keep]
                if not len(cand):
                    continue
            prof = cand % P
            ok = self._dynamic_ok(S, circ[rows], cs[rows, :, self._mid], lo[rows], hi[rows], T[rows, prof, 1:],
                                  V[rows, prof, 1:])
            hit = np.flatnonzero(ok)
            if len(hit):
                a, b = int(rows[hit[0]]), int(prof[hit[0]])
                kap_pts = np.concatenate([[kn], kap[a], [0.0]])
                return {"x": pts_x[a], "y": pts_y[a], "psi": heading[a], "v": V[a, b], "t": T[a, b],
                        "kappa": kap_pts, "s": cor.wrap(sq[a]), "d": dq[a]}
        return None

    # ------------------------------------------------------------------------------------------ output
    def _reconstruct(self, S: _Search, i: int, shot: dict | None) -> Trajectory:
        """Dense, uniformly timed trajectory from the node chain ending at i (plus the shot)."""
        cfg = self.config
        chain = []
        j = i
        while j >= 0:
            chain.append(j)
            j = S.parent[j]
        chain.reverse()
        r = chain[0]
        cols: dict[str, list] = {k: [np.array([v])] for k, v in (
            ("t", S.nt[r]), ("x", S.nx[r]), ("y", S.ny[r]), ("psi", S.npsi[r]), ("v", S.nv[r]),
            ("kappa", S.nk[chain[1]] if len(chain) > 1 else (shot["kappa"][1] if shot else 0.0)),
            ("s", S.ns[r]), ("d", S.nd[r]))}
        L = cfg.primitive_length
        for a, b in zip(chain[:-1], chain[1:]):
            kap = S.nk[b]
            j = int(np.argmin(np.abs(self._ktab - kap)))
            pb = self._pb[j]
            x, y, psi, v0, t = S.nx[a], S.ny[a], S.npsi[a], S.nv[a], S.nt[a]
            c, sn = math.cos(psi), math.sin(psi)
            v1 = S.nv[b]
            vv = np.sqrt(np.maximum(v0 * v0 + (v1 * v1 - v0 * v0) * self._u / L, 0.0))
            cols["t"].append(t + 2.0 * self._u / np.maximum(v0 + vv, 1e-6))
            cols["x"].append(x + c * pb[:, 0] - sn * pb[:, 1])
            cols["y"].append(y + sn * pb[:, 0] + c * pb[:, 1])
            cols["psi"].append(psi + pb[:, 2])
            cols["v"].append(vv)
            cols["kappa"].append(np.full(len(self._u), kap))
            s_a, d_a = S.ns[a], S.nd[a]
            s_b, d_b = S.ns[b], S.nd[b]
            w = self._u / L
            ds = float(self.corridor.gap(s_a, s_b)) if self.corridor.closed else s_b - s_a
            cols["s"].append(self.corridor.wrap(s_a + w * ds))
            cols["d"].append(d_a + w * (d_b - d_a))
        if shot is not None:
            for k in cols:
                cols[k].append(np.asarray(shot[k])[1:])
        arr = {k: np.concatenate(v) for k, v in cols.items()}
        t_raw = arr["t"]
        keep = np.concatenate([[True], np.diff(t_raw) > 1e-9])
        if not keep.all():
            arr = {k: v[keep] for k, v in arr.items()}
            t_raw = arr["t"]
        t_out = np.arange(t_raw[0], t_raw[-1], cfg.output_dt)
        if t_raw[-1] - t_out[-1] > 1e-6:
            t_out = np.append(t_out, t_raw[-1])
        s_un = _unwrap(arr["s"], self.corridor.length) if self.corridor.closed else arr["s"]
        out = {k: np.interp(t_out, t_raw, arr[k]) for k in ("x", "y", "psi", "v", "d")}
        kap_out = arr["kappa"][np.clip(np.searchsorted(t_raw, t_out, side="left"), 0, len(t_raw) - 1)]
        return Trajectory(t=t_out, x=out["x"], y=out["y"], psi=out["psi"], v=out["v"], kappa=kap_out,
                          s=np.asarray(self.corridor.wrap(np.interp(t_out, t_raw, s_un))), d=out["d"])
