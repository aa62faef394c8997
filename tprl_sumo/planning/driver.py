"""The ego driver: the low level of the paper's hierarchy, overriding the ego in SUMO.

Modes: lane keeping (reference = the lane centre with a car-following speed profile: the ego follows the slower
vehicle ahead at its speed) or executing a lane change (reference = the hybrid A* trajectory). An LTV-MPC tracks
the reference every `mpc_every` simulation steps and its input sequence is played out in between; the kinematic
bicycle integrates our own state every step; the emergency brake checks every step and overrides the MPC with
full braking. The pose goes to SUMO (front bumper) so SUMO traffic reacts.

The high level talks to it through `command(0 | 1 | 2)` (stay / change left / change right), which returns
accepted or refused with a reason; completion of a lane change is reported in `events`.
"""

from __future__ import annotations

import bisect
import functools
import math
import weakref
from dataclasses import dataclass, field, replace
from typing import ClassVar, Protocol

import numpy as np

from tprl_sumo.planning.commands import Command, Outcome, Refusal
from tprl_sumo.planning.hybrid_astar import HybridAStar, PlannerConfig, PlanResult, Trajectory
from tprl_sumo.planning.mpc import MPCConfig, MPCSolution, MPCTracker
from tprl_sumo.planning.road import Corridor, ObstaclePrediction, predict_along_frame
from tprl_sumo.planning.safety import EmergencyBrake, EmergencyBrakeConfig
from tprl_sumo.planning.vehicle import VehicleParams, step_scalar
from tprl_sumo.scaling import REFERENCE, Scale, scaled
from tprl_sumo.scenario import VehicleSpec
from tprl_sumo.sim.drivers import take_control
from tprl_sumo.sim.observation import relative_to
from tprl_sumo.sim.route import RouteGeometry
from tprl_sumo.sim.world import BumperPose, World

__all__ = ["CommandResult", "DriverConfig", "PlannerDriver", "Policy", "DriverEvent", "params_from_spec"]


@dataclass(frozen=True)
class CommandResult:
    accepted: bool
    reason: str  # an Outcome (accepted, stay) or a Refusal


@dataclass(frozen=True)
class DriverEvent:
    """Something the driver did, for traces and replays."""

    time: float
    kind: str  # 'command_accepted' | 'command_refused' | 'lane_change_completed' | 'emergency_brake'
    detail: str = ""


class Policy(Protocol):
    """Chooses a high-level command from the world (the rule-based reference, `keep`, or a learned policy)."""

    def act(self, world: World, vid: str, driver: PlannerDriver) -> int: ...


@dataclass
class DriverConfig:
    """Settings of the ego driver (planner, MPC and brake settings in their own sections)."""

    mpc_every: int = 5  # simulation steps per MPC solve (0.1 s at 0.02 s steps)
    follow_headway: float = 1.0  # [s] car following time gap
    follow_min_gap: float = 0.15  # [m] car following standstill gap
    sensing_range: float = 10.0  # [m] vehicles farther along the route are ignored
    prediction_horizon: float = 12.0  # [s] constant-velocity predictions given to the planner
    prediction_dt: float = 0.1  # [s]
    alongside_margin: float = 0.05  # [m] quick 'unsafe' check: a vehicle overlapping the target lane alongside
    completion_d_tol: float = 0.06  # [m] lane change complete when this close to the target lane centre ...
    completion_heading_tol: float = 0.08  # [rad] ... and this aligned with the lane
    plan_lag_tol: float = 0.25  # [s] behind its plan's clock by more than this, the ego's plan is re-timed
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    brake: EmergencyBrakeConfig = field(default_factory=EmergencyBrakeConfig)
    scale_free: bool = True  # the values above are model-car values, scaled to each vehicle (tprl_sumo.scaling);
                             # False: use them as they are, in SI units

    #: how each setting follows the vehicle and net (tprl_sumo.scaling); planner, mpc, brake have their own
    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {
        "follow_min_gap": "body", "sensing_range": "travel", "alongside_margin": "body", "completion_d_tol": "lane",
        "completion_heading_tol": "heading",
    }
    UNSCALED: ClassVar[tuple[str, ...]] = ("mpc_every", "follow_headway", "prediction_horizon", "prediction_dt",
                                           "plan_lag_tol", "planner", "mpc", "brake", "scale_free")

    def for_vehicle(self, spec: VehicleSpec, lane_width: float, leader_decel: float | None = None) -> DriverConfig:
        """These settings for one vehicle on lanes `lane_width` [m] wide: scaled to it unless `scale_free` is
        off; the brake assumes the vehicle ahead brakes at `leader_decel` [m/s^2] (the scenario's label
        parameter `other_decel`) when given."""
        cfg = scaled(self, Scale.of(spec.length, lane_width, spec.desired_speed)) if self.scale_free else self
        if leader_decel is not None and leader_decel != cfg.brake.other_decel:
            cfg = replace(cfg, brake=replace(cfg.brake, other_decel=leader_decel))
        return cfg


def params_from_spec(spec: VehicleSpec) -> VehicleParams:
    """The vehicle model's parameters from a scenario vehicle."""
    return VehicleParams(
        length=spec.length, width=spec.width, wheelbase=spec.wheelbase, max_steer=spec.max_steer,
        max_steer_rate=spec.max_steer_rate, max_accel=spec.max_accel, max_decel=spec.max_decel,
        emergency_decel=spec.emergency_decel, max_speed=max(1.0, 1.5 * spec.desired_speed),
    )


# keyed by the geometry object itself, weakly: an entry goes when its geometry does (route_geometry's LRU cache
# evicts them), so a later geometry that reuses the id cannot get a stale corridor (as an id-keyed dict could)
_CORRIDORS: weakref.WeakKeyDictionary[RouteGeometry, Corridor] = weakref.WeakKeyDictionary()


def corridor_for(geometry: RouteGeometry) -> Corridor:
    """One planning corridor per route geometry (its lookups are precomputed once)."""
    cor = _CORRIDORS.get(geometry)
    if cor is None:
        cor = _CORRIDORS[geometry] = Corridor(frame=geometry.frame, lane_width=geometry.lane_width,
                                              n_lanes=geometry.n_lanes,
                                              net_scale=geometry.lane_width / REFERENCE.lane_width)
    return cor


class PlannerDriver:
    """Hybrid A* + MPC + emergency brake for one ego (use one instance per ego).

    Args:
        config: driver settings.
        policy: optional high-level policy asked every step for a command (e.g. the rule-based one).
    """

    name = "planner"

    def __init__(self, config: DriverConfig | None = None, policy: Policy | None = None) -> None:
        self.base_config = config or DriverConfig()
        self.config = self.base_config  # scaled to the vehicle in `attach`
        self.policy = policy
        self.world: World | None = None
        self.vid = ""
        self.events: list[DriverEvent] = []
        self.brake = EmergencyBrake(self.config.brake)
        self.trajectory: Trajectory | None = None
        self.target_lane = 0
        self.lane = 0
        self.last_plan: PlanResult | None = None
        self.commands_accepted = 0
        self.commands_refused = 0
        self.refusals: dict[str, int] = {}
        self.lane_changes_completed = 0
        self.plan_ms: list[float] = []
        self.mpc_ms: list[float] = []
        self.last_refusal_time: float | None = None
        self.plans: list[tuple[float, Trajectory]] = []  # (time, trajectory) of every accepted lane change
        self._times_key: tuple[float, float] | None = None
        self._state: np.ndarray | None = None
        self._times: np.ndarray = np.empty(0)
        self._times_list: list[float] = []  # _times as floats
        self._traj_times: tuple[Trajectory | None, list[float]] = (None, [])  # see _trajectory_times
        self._footprint_key: tuple | None = None  # see _footprints
        self._footprint: tuple = ()

    # ----------------------------------------------------------------------------------------------- setup
    def attach(self, world: World, vid: str) -> None:
        take_control(world, vid)
        self.world, self.vid = world, vid
        st = world.states[vid]
        self.spec = st.spec
        self.params = params_from_spec(st.spec)
        self.geometry = st.geometry
        self.config = self.base_config.for_vehicle(st.spec, st.geometry.lane_width, world.scenario.labels.other_decel)
        self.brake.config = self.config.brake
        self.frame = st.geometry.frame
        self.corridor = corridor_for(st.geometry)
        self.planner = HybridAStar(self.corridor, self.params, self.config.planner)
        self.mpc = MPCTracker(self.params, self.config.mpc)
        self.dt = world.step_length
        rear_back = self.params.rear_axle_to_centre_dist  # centre -> rear axle distance
        self._rear_back = rear_back
        self._front = self.params.rear_axle_to_front_dist  # rear axle -> front bumper
        self.state = np.array(
            [st.x - rear_back * math.cos(st.psi), st.y - rear_back * math.sin(st.psi), st.psi, st.speed], dtype=float
        )
        self.steer = 0.0
        self.accel = 0.0
        self.lane = self.target_lane = st.lane
        self.trajectory = None
        self._solution: MPCSolution | None = None
        self._solve_step = 0
        self._steps = 0
        self._s_rear = self.frame.project_point(self.state[0], self.state[1], st.s)[0]

    # ------------------------------------------------------------------------------------------ interface
    @property
    def state(self) -> np.ndarray:
        """Our own state [x, y, psi, v] (rear axle; see planning.vehicle). The step integrates plain floats; the
        array is made when asked (the MPC every `mpc_every` steps, the planner on a command)."""
        arr = self._state
        if arr is None:
            arr = self._state = np.array(self._xyzv)
        return arr

    @state.setter
    def state(self, value: np.ndarray) -> None:
        self._state = value
        x0, y0, psi0, v0 = (float(v) for v in value)
        self._xyzv = (x0, y0, psi0, v0)

    @property
    def executing(self) -> bool:
        """A lane-change trajectory is executing (new commands are refused)."""
        return self.trajectory is not None

    def command(self, action: int) -> CommandResult:
        """Stay (0), change left (1) or right (2): accepted, or refused with the reason."""
        if self.world is None:
            raise RuntimeError("PlannerDriver.command before the ego departed (attach not called)")
        if action == Command.STAY:
            return CommandResult(True, Outcome.STAY)
        if action not in (Command.LEFT, Command.RIGHT):
            raise ValueError(f"command must be 0 (stay), 1 (left) or 2 (right), got {action!r}")
        if self.executing:
            return self._refuse(Refusal.EXECUTING)
        target = self.lane + (1 if action == Command.LEFT else -1)
        if not 0 <= target < self.geometry.n_lanes:
            return self._refuse(Refusal.NO_LANE)
        now = self.world.time
        others = self._others()
        if self._alongside(others, target):
            return self._refuse(Refusal.UNSAFE)
        obstacles = self._predictions(others, now)
        lead_speed = self._leader_speed(others, self.lane)
        res = self.planner.plan(self.state.copy(), now, target, obstacles, lead_speed, self.spec.desired_speed,
                                s_hint=self._s_rear)
        self.last_plan = res
        self.plan_ms.append(res.plan_ms)
        if not res.ok or res.trajectory is None:
            return self._refuse(res.reason)
        self.trajectory = res.trajectory
        self.plans.append((now, res.trajectory))
        self.target_lane = target
        self._solution = None  # re-solve against the new reference at the next step
        self.commands_accepted += 1
        self.events.append(DriverEvent(now, "command_accepted", Command(action).name.lower()))
        return CommandResult(True, Outcome.ACCEPTED)

    def _refuse(self, reason: str) -> CommandResult:
        self.commands_refused += 1
        self.refusals[reason] = self.refusals.get(reason, 0) + 1
        assert self.world is not None
        self.last_refusal_time = self.world.time
        self.events.append(DriverEvent(self.world.time, "command_refused", reason))
        return CommandResult(False, reason)

    def stats(self) -> dict:
        """Counters for run summaries (JSON-serialisable)."""
        return {
            "commands_accepted": self.commands_accepted,
            "commands_refused": self.commands_refused,
            "refusals": dict(self.refusals),
            "lane_changes_completed": self.lane_changes_completed,
            "emergency_brakes": self.brake.activations,
            "plan_ms_median": float(np.median(self.plan_ms)) if self.plan_ms else None,
            "mpc_ms_median": float(np.median(self.mpc_ms)) if self.mpc_ms else None,
        }

    # --------------------------------------------------------------------------------------------- control
    def control(self, world: World, vid: str) -> BumperPose:
        if self.policy is not None:
            action = self.policy.act(world, vid, self)
            if action:
                self.command(action)
        st = world.states[vid]
        now = world.time
        others = self._others()
        cfg = self.config
        # lane-change completion
        s_rear = self.frame.project_point(self._xyzv[0], self._xyzv[1], self._s_rear)[0]
        self._s_rear = s_rear
        if self.trajectory is not None:
            d_goal = self.geometry.lane_centre_d(self.target_lane)
            aligned = abs(_wrap(self._xyzv[2] - self.frame.pose_at(s_rear)[2])) < cfg.completion_heading_tol
            if now >= self.trajectory.t[-1] - 1e-9 or (
                abs(st.d - d_goal) < cfg.completion_d_tol and aligned and now >= self.trajectory.t[-1] - 1.0
            ):
                self.trajectory = None
                self.lane = self.target_lane
                self.lane_changes_completed += 1
                self.events.append(DriverEvent(now, "lane_change_completed", f"lane {self.lane}"))
                self._solution = None
        # MPC at its own rate
        if self._solution is None or self._steps - self._solve_step >= cfg.mpc_every:
            if self.trajectory is not None:
                self._retime(now, s_rear)
            ref = self._reference(now, s_rear, others)
            sol = self.mpc.solve(self.state, ref, self.steer)
            self.mpc_ms.append(sol.solve_ms)
            self._solution, self._solve_step = sol, self._steps
        a, delta = self._solution.input_at((self._steps - self._solve_step) * self.dt)
        # emergency brake (independent of the plan)
        d_lo = d_hi = st.d
        if self.trajectory is not None:
            # (bisect_left on the times as floats: np.searchsorted's index; ufunc reduce: what .min() calls)
            t_list = self._trajectory_times()
            k0 = bisect.bisect_left(t_list, now)
            k1 = bisect.bisect_left(t_list, now + cfg.brake.corridor_horizon)
            seg = self.trajectory.d[k0 : max(k1, k0 + 1)]
            if len(seg):
                d_lo, d_hi = min(d_lo, float(np.minimum.reduce(seg))), max(d_hi, float(np.maximum.reduce(seg)))
        p = self.params
        neigh = [(o.id, r_s, d, o.speed, o.spec.length, o.spec.width) for o, r_s, d in others]  # Neighbour rows
        reason = (self.brake.threat_rows(st.speed, p.emergency_decel, p.length, p.width, d_lo, d_hi, neigh, self.dt)
                  or self._crossing_threat(now, s_rear))
        was = self.brake.active
        if self.brake.update(now, reason):
            a = -self.params.emergency_decel
            delta = self.steer
            if not was:
                self.events.append(DriverEvent(now, "emergency_brake", reason))
        # steering rate limit, then integrate our own state
        max_d = self.params.max_steer_rate * self.dt
        lo, hi = self.steer - max_d, self.steer + max_d
        delta = lo if lo > delta else delta  # min(max(delta, lo), hi)
        delta = hi if delta > hi else delta
        self.steer, self.accel = delta, a
        x, y, psi, v = step_scalar(*self._xyzv, a, delta, self.dt, self.params)
        self._xyzv = (x, y, psi, v)
        self._state = None  # `state` builds the array from _xyzv when asked
        self._steps += 1
        front = self._front
        return BumperPose(x + front * math.cos(psi), y + front * math.sin(psi), psi, v)

    # ------------------------------------------------------------------------------------------ internals
    def _retime(self, now: float, s_rear: float) -> None:
        """Shift the plan's clock by the time the ego has fallen behind it (an emergency brake during the lane
        change, a speed it could not reach): the MPC tracks the plan at times `now + k dt`, and a reference far
        ahead of the car pulls it straight at a point up the road, across the inside of a curve (soak
        highway_ring episode 489: braked to 5 m/s in a 28 m/s plan, it left the road by 12 m). The plan's path
        is kept; from where the ego is on it, the plan's own speeds and timing follow."""
        tr = self.trajectory
        assert tr is not None
        along = tr.s - tr.s[0]
        if self.frame.closed:
            along = along % self.frame.length
        t_here = float(np.interp(self.frame.signed_gap(float(tr.s[0]), s_rear), along, tr.t))
        lag = now - t_here
        if lag > self.config.plan_lag_tol:
            self.trajectory = replace(tr, t=tr.t + lag)

    def _crossing_threat(self, now: float, s_rear: float) -> str:
        """Footprint prediction against every vehicle physically near, each along its own lane (junctions)."""
        assert self.world is not None
        bc = self.config.brake
        me = self.world.states[self.vid]
        r2 = bc.predict_range * bc.predict_range
        x, y = me.x, me.y
        near = [o for o in self.world.states.values()
                if o.present and o is not me and (o.x - x) ** 2 + (o.y - y) ** 2 < r2]  # World.others, near
        if not near:
            return ""
        times = self._predict_times(bc.predict_dt, bc.predict_horizon)
        v = max(float(self._xyzv[3]), 0.0)
        decel = self.params.emergency_decel
        # `overlap_threat` reports the first predicted overlap only when it is due within the stopping time plus
        # the slack: the prediction stops there (the same first hit, or none, as over the whole horizon)
        # (bisect on the same floats: np.searchsorted's side="right" index, without its per-call cost)
        m = bisect.bisect_right(self._times_list, v / decel + self.brake.config.predict_slack)
        if m == 0:
            return ""
        t_list = self._times_list[:m]
        if self.trajectory is not None:
            ego_pose = self.trajectory.sample(now + times[:m]).tolist()  # rear axle [x, y, psi, v]
        else:
            ego_pose = self.frame.path_points([s_rear + v * t for t in t_list],
                                              self.geometry.lane_centre_d(self.lane), 0.05)
        lon_e, r_e, ext_e = self._footprint_circles()
        ego_c: list[list[tuple[float, float]] | None] = [None] * m  # made when needed
        margin = self.brake.config.predict_margin
        for o in near:
            lon_o, reach2, far2 = _pair_reach(o.spec.length, o.spec.width, r_e, ext_e, margin)
            s_o, v_o = o.s, o.speed
            path = o.geometry.frame.path_points([s_o + v_o * t for t in t_list], o.d)
            for k, (x, y, psi) in enumerate(path):
                pose = ego_pose[k]
                if (x - pose[0]) * (x - pose[0]) + (y - pose[1]) * (y - pose[1]) > far2:
                    continue
                circles = ego_c[k]
                if circles is None:
                    circles = ego_c[k] = _circles(pose[0], pose[1], pose[2], lon_e)
                c, s = math.cos(psi), math.sin(psi)
                for a in lon_o:
                    ox, oy = x + c * a, y + s * a
                    for ex, ey in circles:
                        if (ex - ox) * (ex - ox) + (ey - oy) * (ey - oy) < reach2:
                            # the first overlap, due within the stopping time plus the slack (as overlap_threat)
                            return f"predicted overlap with {o.id} in {t_list[k]:.1f} s"
        return ""

    def _footprint_circles(self) -> tuple[list[float], float, float]:
        """The ego's covering circles (as `footprint_circles`: n slices, one circle each): offsets along the
        heading from the rear axle [m], radius [m], the largest |offset| [m]; made once per vehicle size."""
        p = self.params
        key = (p.length, p.rear_overhang, p.width)
        if self._footprint_key != key:
            lon_e = _slices(p.length, -float(p.rear_overhang))  # type: ignore[arg-type]
            self._footprint = (lon_e, math.hypot(p.length / _N_CIRCLES / 2.0, p.width / 2.0),
                               max(abs(a) for a in lon_e))
            self._footprint_key = key
        return self._footprint

    def _trajectory_times(self) -> list[float]:
        """The executing trajectory's times [s] as floats (made once per trajectory)."""
        traj = self.trajectory
        if self._traj_times[0] is not traj:
            assert traj is not None
            self._traj_times = (traj, traj.t.tolist())
        return self._traj_times[1]

    def _predict_times(self, dt: float, horizon: float) -> np.ndarray:
        """The emergency brake's prediction times dt, 2 dt, ... up to `horizon` [s] (computed once per setting)."""
        key = (dt, horizon)
        if self._times_key != key:
            self._times = dt * np.arange(1, int(horizon / dt) + 1)
            self._times_list = self._times.tolist()
            self._times_key = key
        return self._times

    def _others(self) -> list[tuple]:
        """(state, r_s, d) of the other present vehicles within sensing range on the ego's road: d [m] is the
        other's lateral position in the ego's route frame (not `state.d`, which is in the other's own route
        frame: a vehicle on a crossing road has d ~ 0 in its own lane wherever it is across the ego's)."""
        assert self.world is not None
        me = self.world.states[self.vid]
        out = []
        for o in self.world.others(self.vid):
            rel = relative_to(me, o)
            if rel is not None and abs(rel[0]) <= self.config.sensing_range:
                out.append((o, rel[0], me.d + rel[1]))
        return out

    def _alongside(self, others: list[tuple], lane: int) -> bool:
        """A vehicle in `lane` overlapping the ego longitudinally (with a margin): no lane change possible."""
        lo, hi = self.geometry.lane_bounds(lane)
        for o, r_s, d in others:
            half_w = 0.5 * o.spec.width
            if d + half_w < lo or d - half_w > hi:
                continue
            if abs(r_s) < 0.5 * (self.params.length + o.spec.length) + self.config.alongside_margin:
                return True
        return False

    def _predictions(self, others: list[tuple], now: float) -> list[ObstaclePrediction]:
        cfg = self.config
        assert self.world is not None
        me_s = self.world.states[self.vid].s
        return [
            predict_along_frame(self.frame, me_s + r_s, d, o.speed, now, cfg.prediction_horizon, cfg.prediction_dt,
                                o.spec.length, o.spec.width, o.id)
            for o, r_s, d in others
        ]

    def _leader(self, others: list[tuple], lane: int):
        lo, hi = self.geometry.lane_bounds(lane)
        best = None
        for o, r_s, d in others:
            if r_s <= 0 or not (lo - 0.5 * o.spec.width < d < hi + 0.5 * o.spec.width):
                continue
            if best is None or r_s < best[1]:
                best = (o, r_s)
        return best

    def _leader_speed(self, others: list[tuple], lane: int) -> float | None:
        lead = self._leader(others, lane)
        return None if lead is None else lead[0].speed

    def _reference(self, now: float, s_rear: float, others: list[tuple]) -> np.ndarray:
        """(H+1, 4) MPC reference [x, y, psi, v] at the MPC's time step."""
        mcfg = self.mpc.config
        H, dt = mcfg.horizon, mcfg.dt
        if self.trajectory is not None:
            times = now + dt * np.arange(H + 1)
            ref = self.trajectory.sample(times)
            past = times > self.trajectory.t[-1]
            if past.any():  # continue along the target lane centre at the final speed
                tail = self._lane_ref(float(self.trajectory.s[-1]), self.target_lane, float(self.trajectory.v[-1]),
                                      int(past.sum()), dt, offset=(times[past][0] - self.trajectory.t[-1]) / dt)
                ref[past] = tail
            return ref
        # lane keeping: car-following (IDM) speed profile on the lane centre, the leader at constant speed
        v = float(self.state[3])
        lead = self._leader(others, self.lane)
        gap = None
        v_lead = 0.0
        if lead is not None:
            o, r_s = lead
            gap, v_lead = r_s - 0.5 * (self.params.length + o.spec.length), o.speed
        p = self.params
        d = self.geometry.lane_centre_d(self.lane)
        curvature_at = self.frame.curvature_at
        v0, a_max, b = self.spec.desired_speed, p.max_accel, p.max_decel
        t_headway, s0 = self.config.follow_headway, self.config.follow_min_gap
        # plain floats (the same arithmetic as on array elements): s_ref[k] = s_rear + s_rel[k]
        s_rel = 0.0
        s_ref = [s_rear + s_rel]
        v_ref = [v]
        # (min(max(x, lo), hi) as conditional expressions: the same value, without the builtin calls)
        # `idm_accel` inlined, its per-call constants hoisted (the same operations on the same floats; max(a, b)
        # as `b if b > a else a`, which keeps a NaN first argument as max does)
        v0_safe = 1e-6 if 1e-6 > v0 else v0
        brake_term = 2.0 * math.sqrt(a_max * b)
        for _ in range(H):
            free = 1.0 - (v / v0_safe) ** 4
            if gap is None:
                acc = a_max * free
            else:
                push = v * t_headway + v * (v - v_lead) / brake_term
                s_star = s0 + (push if push > 0.0 else 0.0)
                acc = a_max * (free - (s_star / (1e-3 if 1e-3 > gap else gap)) ** 2)
            acc = -b if -b > acc else acc
            acc = a_max if acc > a_max else acc
            v_new = v + acc * dt
            v_new = 0.0 if 0.0 > v_new else v_new
            v_new = v0 if v_new > v0 else v_new
            ds = 0.5 * (v + v_new) * dt
            if gap is not None:
                gap += v_lead * dt - ds
            v = v_new
            # metres driven at offset d advance the reference line by ds / (1 - kappa d)
            stretch = 1.0 - curvature_at(s_rear + s_rel) * d
            stretch = 0.2 if 0.2 > stretch else stretch
            s_rel = s_rel + ds / stretch
            s_ref.append(s_rear + s_rel)
            v_ref.append(v)
        pts = self.frame.path_points(s_ref, d, 0.05)  # [(x, y, tangent heading 5 cm ahead)]
        flat: list[float] = []
        psi_prev = pts[0][2]
        smooth = True
        for (x, y, psi), vk in zip(pts, v_ref):
            smooth = smooth and abs(psi - psi_prev) < math.pi
            psi_prev = psi
            flat += (x, y, psi, vk)
        out = np.array(flat).reshape(H + 1, 4)
        if smooth:  # np.unwrap's zero corrections: psi[1:] + 0.0 (turns -0.0 into 0.0, nothing else)
            out[1:, 2] += 0.0
        else:
            out[:, 2] = np.unwrap(out[:, 2])
        return out

    def _lane_ref(self, s0: float, lane: int, v: float, n: int, dt: float, offset: float = 1.0) -> np.ndarray:
        d = self.geometry.lane_centre_d(lane)
        stretch = max(1.0 - self.frame.curvature_at(s0) * d, 0.2)
        s = s0 + v * dt * (np.arange(n) + offset) / stretch
        xy = self.frame.xy(s, np.full(n, d))
        psi = np.asarray(self.frame.heading(s + 0.05), dtype=float)
        return np.column_stack([xy, psi, np.full(n, v)])


_N_CIRCLES = 3  # covering circles per footprint in the crossing prediction


def _slices(length: float, back: float) -> list[float]:
    """Centres of `_N_CIRCLES` equal slices of a footprint `length` [m] long, from `back` [m] (<= 0) behind
    the reference point, as offsets along the heading [m] (as `footprint_circles`)."""
    seg = length / _N_CIRCLES
    return [back + seg * (i + 0.5) for i in range(_N_CIRCLES)]


@functools.lru_cache(maxsize=64)
def _pair_reach(length: float, width: float, r_e: float, ext_e: float, margin: float
                ) -> tuple[list[float], float, float]:
    """Another vehicle's circle offsets along its heading [m] (about its centre), the squared distance [m^2]
    of two circle centres that touch (with the margin), and the squared distance [m^2] of the two reference
    points beyond which no circles touch (triangle inequality; 1 nm keeps rounding on the safe side). Pure
    in its arguments (cached: the same floats every step; callers must not modify the list)."""
    lon_o = _slices(length, -0.5 * length)
    reach = r_e + math.hypot(length / _N_CIRCLES / 2.0, width / 2.0) + margin
    far = ext_e + max(abs(a) for a in lon_o) + reach + 1e-9
    return lon_o, reach * reach, far * far


def _circles(x: float, y: float, psi: float, lon: list[float]) -> list[tuple[float, float]]:
    """Circle centres at offsets `lon` [m] along the heading psi from (x, y): one pose of
    `planning.vehicle.footprint_circles` (same arithmetic; math.cos/sin are numpy's on float64)."""
    c, s = math.cos(psi), math.sin(psi)
    return [(x + c * a, y + s * a) for a in lon]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
