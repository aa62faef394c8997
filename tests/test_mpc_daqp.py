"""The condensed MPC QP solved by DAQP (``MPCConfig(solver="daqp")``, the default) against the sparse one solved
by OSQP (``solver="osqp"``). The behaviour both must show (tracking, constraints, fallbacks on bad numbers) is
tested for each solver in test_mpc.py; here: that they solve the same QP, and DAQP's own failure paths.

Tolerances: OSQP stops at eps_abs = eps_rel = 1e-4 on its residuals, DAQP solves the same QP to its active-set
precision (~1e-6 on the constraints, the optimum otherwise exact). The input block of the Hessian has curvature
at least 2 min(w_accel, w_steer) = 2, so OSQP's first inputs are within a few 1e-4 of the exact optimum; we accept
5e-4 (rad, m/s^2: 0.1 % of the steering range) between the two first inputs (measured on the bench's drives:
<= 9e-5 rad, <= 3.2e-5 m/s^2). The plan's tail is weakly determined (OSQP's tolerance shows up to ~1e-3 rad
there) and is not compared input by input; the exact check is that DAQP's states and inputs are feasible for the
sparse QP and no worse in its objective.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.sparse as sp

pytest.importorskip("daqp", reason="the 'daqp' package is not installed (MPCConfig(solver='daqp') needs it)")

from test_mpc import (
    DT,
    FULL,
    SIM_DT,
    H,
    P,
    _bench_case,
    full_scale_config,
)

from tprl_sumo.bench import mpc as mpc_bench
from tprl_sumo.bench.mpc import bench_mpc
from tprl_sumo.planning.mpc import MPCConfig, MPCTracker, reference_from_path
from tprl_sumo.planning.vehicle import rollout, step, wrap_angle
from tprl_sumo.sim.frenet import FrenetFrame

DAQP = MPCConfig(solver="daqp")
FIRST_INPUT_TOL = 5e-4


def daqp_of(cfg: MPCConfig) -> MPCConfig:
    return dataclasses.replace(cfg, solver="daqp")


def test_solver_is_validated() -> None:
    with pytest.raises(ValueError, match="solver"):
        MPCConfig(solver="qpoases")
    assert "solver" in MPCConfig.UNSCALED and MPCConfig().solver == "daqp"


def test_solution_fields_and_prediction() -> None:
    tracker = MPCTracker(P, DAQP)
    line = FrenetFrame([[0.0, 0.0], [10.0, 0.0]])
    sol = tracker.solve([0.0, 0.02, 0.0, 0.5], reference_from_path(line, 0.0, 0.5, DT, H), 0.0)
    assert sol.ok and sol.status == "solved"
    assert sol.inputs.shape == (H, 2) and sol.states.shape == (H + 1, 4)
    assert (sol.accel, sol.steer) == (sol.inputs[0, 0], sol.inputs[0, 1])
    assert sol.iterations >= 1 and sol.solve_ms > 0.0
    np.testing.assert_array_equal(sol.states[0], [0.0, 0.02, 0.0, 0.5])
    assert sol.steer < 0.0  # left of a +x line: steer right
    # the states are the linearised prediction: close to the exact bicycle under the same inputs
    exact = rollout(sol.states[0], sol.inputs, DT, P)
    assert np.abs(exact[:, :2] - sol.states[:, :2]).max() < 2e-3


def _drive(name: str, lead: MPCTracker, follow: MPCTracker, same_plan: bool = False):
    """Bench case `name` driven closed loop by `lead`; at every solve `follow` gets the same call (with
    `same_plan`, after taking the lead's previous plan and fallback count: the same nominal). Yields
    (measured state, lead's solution, follow's solution) per solve."""
    cfg, path, reference, x = _bench_case(name)
    every = int(round(cfg.period / SIM_DT))
    accel = steer = 0.0
    for i in range(int(round((path.length - 1.0) / x[3] / SIM_DT))):
        if i % every == 0:
            meas = x.copy()
            meas[2] = wrap_angle(meas[2])
            ref = reference(i * SIM_DT, meas)
            if same_plan:
                follow._prev = None if lead._prev is None else tuple(a.copy() for a in lead._prev)
                follow._fallback_age = lead._fallback_age
            a, b = lead.solve(meas, ref, steer), follow.solve(meas, ref, steer)
            yield meas, a, b
            accel, steer = a.accel, a.steer
        x = step(x, accel, steer, SIM_DT, P)


@pytest.mark.parametrize("name", ["lane_change", "curve", "junction", "junction_fast"])
def test_first_inputs_agree_with_osqp_along_the_bench_drives(name: str) -> None:
    """Both trackers get the same calls (the OSQP tracker drives); their first inputs agree to OSQP's tolerance."""
    cfg = _bench_case(name)[0]
    worst = np.zeros(2)
    for _, a, b in _drive(name, MPCTracker(P, cfg), MPCTracker(P, daqp_of(cfg))):
        assert a.ok and b.status == "solved"
        worst = np.maximum(worst, np.abs(a.inputs[0] - b.inputs[0]))
    assert np.all(worst < FIRST_INPUT_TOL), f"max |da|, |dsteer| = {worst}"


def _sparse_qp(tracker: MPCTracker) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
    """The QP the OSQP tracker handed over last (relative to the car)."""
    n, m = tracker._n, len(tracker._l)
    p_ind, p_ptr = tracker._pattern["P"]
    a_ind, a_ptr = tracker._pattern["A"]
    Pm = sp.csc_matrix((tracker._Px, p_ind, p_ptr), shape=(n, n))
    Am = sp.csc_matrix((tracker._Ax, a_ind, a_ptr), shape=(m, n))
    return Pm, tracker._q.copy(), Am, tracker._l.copy(), tracker._u.copy()


@pytest.mark.parametrize("name", ["lane_change", "curve", "junction_fast"])
def test_condensed_solution_solves_the_sparse_qp(name: str) -> None:
    """With the same previous plan (so the same nominal), DAQP's states and inputs satisfy the sparse QP's
    dynamics rows exactly (the states are the recursion of the same linearisation), its bounds to DAQP's
    tolerance, and score no worse in its objective than OSQP's own solution."""
    cfg = _bench_case(name)[0]
    osqp_t, daqp_t = MPCTracker(P, cfg), MPCTracker(P, daqp_of(cfg))
    checked = 0
    for meas, b, a in _drive(name, daqp_t, osqp_t, same_plan=True):  # DAQP drives; a: OSQP's, b: DAQP's
        assert a.ok and b.ok
        Pm, q, Am, lo, hi = _sparse_qp(osqp_t)
        rel = b.states.copy()
        rel[:, :2] -= meas[:2]
        z_b = np.concatenate([rel.ravel(), b.inputs.ravel()])
        z_a = np.concatenate([(a.states - np.r_[meas[:2], 0, 0]).ravel(), a.inputs.ravel()])
        az = Am @ z_b
        n_dyn = 4 * (H + 1)
        np.testing.assert_allclose(az[:n_dyn], lo[:n_dyn], rtol=0, atol=1e-9)  # x0 and the dynamics
        assert np.all(az[n_dyn:] >= lo[n_dyn:] - 1e-6) and np.all(az[n_dyn:] <= hi[n_dyn:] + 1e-6)
        sym = Pm + sp.triu(Pm, 1).T  # OSQP's P is the upper triangle
        obj_a = 0.5 * z_a @ (sym @ z_a) + q @ z_a
        obj_b = 0.5 * z_b @ (sym @ z_b) + q @ z_b
        assert obj_b <= obj_a + 1e-6 * max(1.0, abs(obj_a)), (obj_b, obj_a)
        checked += 1
    assert checked > 50


def test_closed_loop_tracking_no_worse_than_osqp() -> None:
    """The bench's three drives, each solver in its own closed loop."""
    ref, got = bench_mpc(seed=0), bench_mpc(seed=0, config=DAQP)
    assert got["n_fallbacks"] == 0 and got["n_solves"] == ref["n_solves"]
    for key in ("lateral_rms_m", "lateral_max_m", "lateral_max_after_2s_m"):
        assert got[key] <= ref[key] * 1.01 + 1e-6, (key, got[key], ref[key])
    for name, sc in got["scenarios"].items():  # type: ignore[union-attr]
        assert sc["lateral_rms_m"] <= ref["scenarios"][name]["lateral_rms_m"] * 1.01 + 1e-6, name  # type: ignore[index]


# ---------------------------------------------------------------- bad numbers, solver failures

def test_iteration_limit_falls_back() -> None:
    """A solve that needs active constraints (steer saturated) cannot finish in one active-set iteration."""
    line = FrenetFrame([[-10.0, 0.5], [50.0, 0.5]])
    sol = MPCTracker(P, MPCConfig(solver="daqp", max_iter=1)).solve(
        [0.0, 0.0, 0.0, 0.556], reference_from_path(line, 0.0, 0.556, DT, H), 0.0)
    assert sol.status.startswith("fallback_brake") and "iteration limit" in sol.status
    assert sol.accel == -P.max_decel and sol.iterations >= 0


class _Broken:
    """Stands in for DAQP's workspace: a failing exit flag or an exception."""

    def __init__(self, flag: int | None = None, update_flag: int = 0) -> None:
        self.flag, self.update_flag = flag, update_flag

    def update(self, **kwargs: object) -> int:
        return self.update_flag

    def solve(self) -> tuple[np.ndarray, float, int, dict]:
        if self.flag is None:
            raise RuntimeError("boom")
        return np.full(2 * H, np.nan if self.flag > 0 else 0.0), 0.0, self.flag, {"iterations": 7}


@pytest.mark.parametrize("broken, why", [
    (_Broken(flag=-1), "DAQP exitflag -1 (infeasible)"),
    (_Broken(flag=1), "DAQP returned non-finite inputs"),
    (_Broken(update_flag=-5), "DAQP update exitflag -5 (non-convex)"),
    (_Broken(flag=None), "DAQP raised RuntimeError: boom"),
])
def test_solver_failure_falls_back(broken: _Broken, why: str) -> None:
    line = FrenetFrame([[-10.0, 0.0], [50.0, 0.0]])
    tracker = MPCTracker(P, DAQP)
    tracker._qp = broken
    sol = tracker.solve([0.0, 0.1, 0.0, 0.5], reference_from_path(line, 0.0, 0.5, DT, H), 0.0)
    assert sol.status.startswith("fallback_brake") and why in sol.status, sol.status
    assert sol.accel == -P.max_decel and np.all(np.diff(sol.states[:, 3]) <= 0.0)


def test_warm_start_off_solves_the_same() -> None:
    """warm_start=False: nominal = the reference and an empty working set each call; the same QP as OSQP's
    without warm start (which, cold, stops ~30 iterations in and further from the optimum: 2e-3 here)."""
    cfg, path, reference, x = _bench_case("curve")
    a_t = MPCTracker(P, DAQP)
    b_t = MPCTracker(P, dataclasses.replace(DAQP, warm_start=False))
    c_t = MPCTracker(P, dataclasses.replace(cfg, warm_start=False))  # OSQP
    steer = 0.0
    for i in range(40):
        meas = x.copy()
        meas[2] = wrap_angle(meas[2])
        ref = reference(i * DT, meas)
        a, b, c = a_t.solve(meas, ref, steer), b_t.solve(meas, ref, steer), c_t.solve(meas, ref, steer)
        assert a.ok and b.ok and c.ok
        assert abs(b.steer - c.steer) < 2e-3 and abs(b.accel - c.accel) < 2e-3
        steer = a.steer
        for _ in range(5):
            x = step(x, a.accel, a.steer, SIM_DT, P)
    assert math.isfinite(steer)


def test_full_scale_exact_where_osqp_stops_at_its_tolerance() -> None:
    """A 4.5 m car at 28 m/s in a 150 m curve, both trackers from the same previous plan: OSQP's warm-started
    solves stop with the dynamics rows violated by ~1e-3 and a first acceleration up to 0.4 m/s^2 from the
    optimum (the along-track cost is flat at this scale); DAQP's solution is feasible to 1e-9 and no worse in
    the objective, and the steering agrees."""
    cfg = full_scale_config()
    path = FrenetFrame(mpc_bench.arc_path((0.0, 0.0), 0.3, [(60.0, 0.0), (200.0, 1 / 150.0)], ds=0.5))
    osqp_t, daqp_t = MPCTracker(FULL, cfg), MPCTracker(FULL, daqp_of(cfg))
    speeds = np.linspace(28.0, 23.0, H + 1)
    x, steer = np.array([0.0, 0.0, 0.3, 28.0]), 0.0
    for _ in range(10):
        ref = reference_from_path(path, path.project(x[0], x[1], extend=True)[0], speeds, DT, H)
        osqp_t._prev = None if daqp_t._prev is None else tuple(a.copy() for a in daqp_t._prev)
        a, b = osqp_t.solve(x, ref, steer), daqp_t.solve(x, ref, steer)
        Pm, q, Am, lo, hi = _sparse_qp(osqp_t)
        sym = Pm + sp.triu(Pm, 1).T
        off = np.r_[x[:2], 0.0, 0.0]
        z_a = np.concatenate([(a.states - off).ravel(), a.inputs.ravel()])
        z_b = np.concatenate([(b.states - off).ravel(), b.inputs.ravel()])
        az = Am @ z_b
        assert np.all(az >= lo - 1e-9) and np.all(az <= hi + 1e-9)
        assert 0.5 * z_b @ (sym @ z_b) + q @ z_b <= 0.5 * z_a @ (sym @ z_a) + q @ z_a + 1e-9
        assert abs(a.steer - b.steer) < 1e-3
        steer = b.steer
        for _ in range(5):
            x = step(x, b.accel, b.steer, SIM_DT, FULL)


# ---------------------------------------------------------------- the numba kernels

def test_numba_kernels_match_the_numpy_path() -> None:
    """The kernels of tprl_sumo.planning._mpc_numba against the numpy version (``_nb = None``), both from the same
    previous plan along the bench drives: the bounds bit for bit, the QP and the solution to the last bits (the
    sums of E'E and S [u; 1] run in another order than BLAS's, sin/cos/tan are libm's)."""
    pytest.importorskip("numba")
    worst = np.zeros(3)
    for name in ("lane_change", "curve", "junction_fast"):
        cfg = _bench_case(name)[0]
        a_t, b_t = MPCTracker(P, daqp_of(cfg)), MPCTracker(P, daqp_of(cfg))
        assert a_t._nb is not None
        b_t._nb = None
        for _, a, b in _drive(name, a_t, b_t, same_plan=True):  # the kernels drive, numpy follows
            assert a.status == b.status == "solved"
            np.testing.assert_array_equal(a_t._bu, b_t._bu)
            np.testing.assert_array_equal(a_t._bl, b_t._bl)
            scale = np.abs(b_t._hess).max()
            worst = np.maximum(worst, [np.abs(a_t._hess - b_t._hess).max() / scale,
                                       np.abs(a_t._grad - b_t._grad).max() / max(1.0, np.abs(b_t._grad).max()),
                                       max(np.abs(a.inputs - b.inputs).max(), np.abs(a.states - b.states).max())])
    assert np.all(worst < [1e-12, 1e-12, 1e-10]), worst


def test_the_osqp_path_does_not_import_numba() -> None:
    """numba (~100 MB, a compile) is loaded by the daqp path only."""
    import subprocess
    import sys

    code = ("import sys; import numpy as np; from tprl_sumo.planning.mpc import MPCTracker, MPCConfig; "
            "from tprl_sumo.planning.vehicle import VehicleParams; "
            "t = MPCTracker(VehicleParams(), MPCConfig(solver='osqp')); "
            "r = np.zeros((21, 4)); r[:, 0] = np.arange(21) * 0.05; r[:, 3] = 0.5; "
            "assert t.solve([0, 0, 0, 0.5], r, 0.0).ok; print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_warm_up_solves_a_straight_lane(solver: str) -> None:
    """`warm_up` (the decision server calls it at start): one solve that must succeed, its wall time back."""
    from tprl_sumo.planning.mpc import warm_up

    took = warm_up(MPCConfig(solver=solver))
    assert math.isfinite(took) and took >= 0.0
