"""The per-step fast paths (issue 12) give exactly what the plain formulations they replace gave.

Each reference below is the code the fast path replaced (vectorised numpy or the general loop), kept here as the
specification: results must be equal, not close (the golden runs of test_golden.py check the whole drive).
"""

from __future__ import annotations

import bisect
import math
import random
from pathlib import Path

import numpy as np
import pytest

from tprl_sumo import scenario
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.planning.safety import EmergencyBrake, Neighbour
from tprl_sumo.planning.vehicle import VehicleParams, footprint_circles, step, step_scalar
from tprl_sumo.sim import observation
from tprl_sumo.sim.frenet import FrenetFrame
from tprl_sumo.sim.route import route_geometry
from tprl_sumo.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
OVAL = ROOT / "scenarios" / "oval_train.toml"


# ---------------------------------------------------------------------------------------------- references
def _project_point_ref(f: FrenetFrame, x: float, y: float, s_hint: float) -> tuple[float, float]:
    """FrenetFrame.project_point as it was (modulo per segment, tuple per improvement)."""
    ax, ay, ux, uy, ln, s0 = f._py
    n = len(ax)
    centre = bisect.bisect_right(s0, s_hint % f.length if f.closed else s_hint) - 1
    centre = min(max(centre, 0), n - 1)
    for _ in range(64):
        best = (math.inf, 0, 0.0, 0.0)
        for k in range(centre - 3, centre + 4):
            if f.closed:
                j = k % n
            elif 0 <= k < n:
                j = k
            else:
                continue
            rx, ry = x - ax[j], y - ay[j]
            t = rx * ux[j] + ry * uy[j]
            t = 0.0 if t < 0.0 else (ln[j] if t > ln[j] else t)
            ex, ey = rx - t * ux[j], ry - t * uy[j]
            dist2 = ex * ex + ey * ey
            if dist2 < best[0] - 1e-15:
                best = (dist2, k, t, ux[j] * ry - uy[j] * rx)
        if abs(best[1] - centre) < 3 or (not f.closed and best[1] in (0, n - 1)):
            break
        centre = best[1]
    _, k, t, d = best
    j = k % n if f.closed else k
    s = s0[j] + t
    if f.closed and s >= f.length:
        s -= f.length
    return s, d


def _xy_ref(f: FrenetFrame, s, d) -> np.ndarray:
    """FrenetFrame.xy as it was (normal vector stacked, then added)."""
    s = f.wrap(np.asarray(s, dtype=float))
    d = np.asarray(d, dtype=float)
    i = f._segment(s)
    u = f._dir[i]
    base = f._a[i] + u * (s - f.s_nodes[i])[..., None]
    normal = np.stack([-u[..., 1], u[..., 0]], axis=-1)
    return base + normal * d[..., None]


def _frames() -> list[FrenetFrame]:
    rng = np.random.default_rng(4)
    out = []
    sc = scenario.load(OVAL)
    g = route_geometry(str(sc.net_file), sc.vehicles[0].route, True)
    out += [ch.frame for ch in g.chains]
    for n in (2, 3, 5, 7, 9, 30):
        for closed in (False, True):
            pts = np.cumsum(rng.uniform([-1.0, -1.0], [2.0, 1.0], size=(n, 2)), axis=0)
            try:
                out.append(FrenetFrame(pts, closed=closed))
            except ValueError:
                pass
    return out


FRAMES = _frames()


# ------------------------------------------------------------------------------------------------- Frenet
@pytest.mark.parametrize("k", range(len(FRAMES)))
def test_frenet_scalar_paths_equal_the_general_forms(k: int) -> None:
    f = FRAMES[k]
    rng = random.Random(k)
    lo, hi = f.points.min(axis=0) - 2.0, f.points.max(axis=0) + 2.0
    for _ in range(2000):
        x, y = rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])
        hint = rng.choice([rng.uniform(-0.5 * f.length, 1.5 * f.length), 0.0, f.length])
        assert f.project_point(x, y, hint) == _project_point_ref(f, x, y, hint)
        s = rng.uniform(-f.length, 2.0 * f.length)
        assert f.heading_at(s) == f.pose_at(s)[2]
        if f.closed:
            w = f.wrap(s)
            assert w == np.mod(s, f.length) and type(w) is np.float64
    for _ in range(50):
        s = rng.uniform(-f.length, 2.0 * f.length) + np.linspace(0.0, rng.uniform(0.0, 3.0), 21)
        d = rng.uniform(-0.5, 0.5)
        for dd in (d, np.full(len(s), d), np.linspace(-0.3, 0.3, len(s))):
            np.testing.assert_array_equal(f.xy(s, dd), _xy_ref(f, s, dd))
        np.testing.assert_array_equal(f.xy(float(s[0]), d), _xy_ref(f, float(s[0]), d))
        for ahead in (0.0, 0.05):
            got = f.path_points(s.tolist(), d, ahead)
            xy, psi = f.xy(s, d), f.heading(s + ahead)
            assert got == [(float(a), float(b), float(c)) for (a, b), c in zip(xy, psi)]


# -------------------------------------------------------------------------------------- vehicle, brake
def test_step_scalar_equals_the_array_step() -> None:
    p = VehicleParams()
    rng = random.Random(1)
    for _ in range(2000):
        x = [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3), rng.uniform(-0.2, 1.0)]
        a, dl = rng.uniform(-3.0, 1.0), rng.uniform(-0.8, 0.8)
        got = step_scalar(*x, a, dl, 0.02, p)
        ref = step(np.array(x), a, dl, 0.02, p)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_threat_rows_is_threat() -> None:
    brake = EmergencyBrake()
    rng = random.Random(2)
    for _ in range(2000):
        neigh = [Neighbour(f"v{i}", rng.uniform(-2, 3), rng.uniform(-0.5, 0.5), rng.uniform(0, 0.6), 0.5, 0.25)
                 for i in range(rng.randint(0, 3))]
        rows = [(o.vid, o.r_s, o.d, o.speed, o.length, o.width) for o in neigh]
        args = (rng.uniform(0, 0.6), 2.0, 0.5, 0.25, rng.uniform(-0.3, 0.1), rng.uniform(0.1, 0.6))
        assert brake.threat(*args, neigh, 0.02) == brake.threat_rows(*args, rows, 0.02)


def _crossing_ref(drv: PlannerDriver, now: float, s_rear: float) -> str:
    """PlannerDriver._crossing_threat as it was: numpy circles over the whole horizon, then overlap_threat."""
    bc = drv.config.brake
    me = drv.world.states[drv.vid]
    near = [o for o in drv.world.others(drv.vid)
            if (o.x - me.x) ** 2 + (o.y - me.y) ** 2 < bc.predict_range * bc.predict_range]
    if not near:
        return ""
    times = bc.predict_dt * np.arange(1, int(bc.predict_horizon / bc.predict_dt) + 1)
    v = max(float(drv._xyzv[3]), 0.0)
    if drv.trajectory is not None:
        traj = drv.trajectory.sample(now + times)
    else:
        d = drv.geometry.lane_centre_d(drv.lane)
        s_path = s_rear + v * times
        xy = drv.frame.xy(s_path, np.full(len(times), d))
        psi = np.asarray(drv.frame.heading(s_path + 0.05), dtype=float)
        traj = np.column_stack([xy, psi, np.full(len(times), v)])
    ego_c, r_e = footprint_circles(traj, drv.params)
    for o in near:
        g = o.geometry
        s_o = o.s + o.speed * times
        xy_o = g.frame.xy(s_o, np.full(len(times), o.d))
        psi_o = np.asarray(g.frame.heading(s_o), dtype=float)
        seg = o.spec.length / 3
        lon = -0.5 * o.spec.length + seg * (np.arange(3) + 0.5)
        c, s = np.cos(psi_o), np.sin(psi_o)
        other_c = np.empty((len(times), 3, 2))
        other_c[..., 0] = xy_o[:, 0, None] + c[:, None] * lon
        other_c[..., 1] = xy_o[:, 1, None] + s[:, None] * lon
        r_o = math.hypot(seg / 2.0, o.spec.width / 2.0)
        why = drv.brake.overlap_threat(ego_c, other_c, r_e, r_o, times, v, drv.params.emergency_decel, o.id)
        if why:
            return why
    return ""


def test_crossing_threat_and_relative_to_equal_their_references() -> None:
    """Along a rule-policy drive, and with the target moved around the ego (predicted overlaps)."""
    sc = scenario.load(OVAL)
    drv = PlannerDriver(policy=RulePolicy())
    rng = random.Random(3)
    hits = 0
    with World(sc, {"ego": drv}) as world:
        world.reset_until_departed()
        ego, target = world.states["ego"], world.states["target"]
        for k in range(6000):
            world.step()
            if k % 7:
                continue
            saved = (target.x, target.y, target.s, target.d, target.speed)
            for trial in range(3):
                if trial:  # put the target somewhere near the ego, on the road or across it
                    target.s = ego.s + rng.uniform(-1.5, 1.5)
                    target.d = rng.uniform(-0.3, 0.8)
                    target.x, target.y, _ = target.geometry.frame.pose_at(target.s, target.d)
                    target.speed = rng.uniform(0.0, 0.6)
                now, s_rear = world.time, drv._s_rear
                want = _crossing_ref(drv, now, s_rear)
                assert drv._crossing_threat(now, s_rear) == want
                hits += bool(want)
                assert observation.relative_to(ego, target) == observation._relative_to(ego, target)
            target.x, target.y, target.s, target.d, target.speed = saved
    assert hits > 20  # the comparison covered predicted overlaps, not only the empty answer


def test_relative_to_memo_follows_the_states() -> None:
    sc = scenario.load(OVAL)
    with World(sc) as world:
        world.reset_until_departed()
        ego, target = world.states["ego"], world.states["target"]
        first = observation.relative_to(ego, target)
        assert observation.relative_to(ego, target) == first
        target.s += 0.25
        target.x, target.y, _ = target.geometry.frame.pose_at(target.s, target.d)
        moved = observation.relative_to(ego, target)
        assert moved == observation._relative_to(ego, target) and moved != first


@pytest.mark.parametrize("variant", ["no-skip", "period-skip", "tprl"])
def test_step_agent_equals_step(variant: str) -> None:
    """`TPRLParallelEnv.step_agent` (the single-agent env's path) gives the row `StepRow.of` makes of `step`'s
    dicts, and the same refusal reasons, for one seed and one action stream across an episode end."""
    from tprl_sumo.envs import make_parallel_env
    from tprl_sumo.envs.torchrl_env import StepRow

    env = make_parallel_env(OVAL, variant=variant, decision_period=25, max_time=12.0)
    try:
        runs = []
        for fast in (False, True):
            rng = random.Random(5)
            env.reset(seed=11)
            rows, reasons = [], []
            for _ in range(1300 if variant != "tprl" else 60):
                act = rng.randrange(3)
                if fast:
                    row = StepRow.of_step(env.step_agent("ego", act))
                else:
                    obs, rew, term, trunc, infos = env.step({"ego": act})
                    row = StepRow.of(obs["ego"], infos["ego"], float(rew["ego"]), bool(term["ego"]),
                                     bool(trunc["ego"]))
                rows.append(row)
                reasons.append(env.last_reason["ego"])
                if row.done:
                    env.reset()
            runs.append((rows, reasons))
        (slow_rows, slow_reasons), (fast_rows, fast_reasons) = runs
        assert slow_reasons == fast_reasons
        assert any(r.done for r in slow_rows) and any(r.refused for r in slow_rows)
        for a, b in zip(slow_rows, fast_rows, strict=True):
            assert a.observation.dtype == b.observation.dtype and np.array_equal(a.observation, b.observation)
            assert a.rule_reward.dtype == b.rule_reward.dtype and np.array_equal(a.rule_reward, b.rule_reward)
            assert a[2:] == b[2:] and [type(x) for x in a[2:]] == [type(x) for x in b[2:]]
    finally:
        env.close()
