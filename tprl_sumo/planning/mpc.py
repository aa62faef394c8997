"""Linear time-varying MPC tracking a reference with the kinematic bicycle: one QP per control period, solved by
DAQP on the condensed QP (the default) or by OSQP on the sparse one (``MPCConfig.solver``).

Why this shape: the tracker runs inside RL training at every control period, so nothing may be rebuilt per
call.

DAQP (``solver = "daqp"``, the default): the QP condensed onto the 2H inputs (the states eliminated by the
forward recursion of the same linearised dynamics, see :meth:`MPCTracker._build_condensed`), solved by DAQP's
dual active-set method to its own precision, hot-started from the previous working set. The per-solve
arithmetic around DAQP runs as numba kernels (:mod:`tprl_sumo.planning._mpc_numba`, imported by this path only;
without numba the numpy version :meth:`MPCTracker._solve_condensed_numpy` runs). Measured
(``tools/mpc_solver_split.py``, alternated, idle): median whole call ~110-116 us (DAQP's update, i.e. its
refactorisation of the changed Hessian, ~40 us; its solve ~6 us; the kernels ~27 us) against ~275-284 us with
OSQP; the first solve of a process costs 0.2-0.8 s with numba's on-disk cache (4-7 s compiling without) and
numba adds ~110 MB of RSS. It is the default because it is exact where OSQP stops at its tolerance (at full
scale OSQP's first accelerations differ from the optimum by up to 0.4 m/s^2) and 2.5x cheaper
(docs/performance.md, "Issue 12, the DAQP path the default").

OSQP (``solver = "osqp"``): the QP over states and inputs, sparse, set up once with a fixed sparsity pattern;
each :meth:`MPCTracker.solve` only recomputes the numbers -- the bicycle's discrete Jacobians along a nominal
trajectory, the cost's rotation into the reference frame, the bounds -- writes them into OSQP's CSC data
through a precomputed index map and calls ``update`` + ``solve`` warm-started from the shifted previous
solution. The per-call numbers are computed with few, stacked numpy operations (a call on a 20-element
array costs about as much as its arithmetic, so the count of calls is the cost), each entry by the same
floating-point operations in the same order as the plain per-entry formulas (the QP is bit-for-bit the
one they give; ``tests/test_mpc.py`` checks that against a reference build), and OSQP's extension object
is called directly, without the Python wrapper's per-call bookkeeping.

Model: the exact discrete bicycle of :func:`tprl_sumo.planning.vehicle.step` (constant inputs over ``dt``
move the rear axle on an arc), linearised at each stage about the nominal trajectory (the previous
solution shifted by one control period, or the reference when there is none). The prediction therefore
matches the simulation up to linearisation error only.

Cost (sum over stages k = 1..H, the terminal stage weighted ``terminal_factor`` times more):
``w_lat e_lat^2 + w_lon e_lon^2 + w_heading e_psi^2 + w_speed e_v^2`` with the position error resolved in
the reference's frame, plus ``w_accel (a - a_ref)^2 + w_steer (delta - delta_ref)^2`` where ``a_ref``,
``delta_ref`` are the feed-forward inputs implied by the reference (so curves are tracked without steady
offset), plus ``w_steer_rate (delta_k - delta_{k-1})^2 / dt^2`` including the step from the steer applied now.

Constraints: ``|delta| <= max_steer``, ``|delta_k - delta_{k-1}| <= max_steer_rate * dt`` (the first step
from ``prev_steer`` over ``min(control_period, dt)``), ``-max_decel <= a <= max_accel``,
``0 <= v <= max_speed``.
The speed upper bound is relaxed to what braking can reach when the car starts above ``max_speed``, so the QP
is feasible for every finite state; non-finite input or a solver failure returns a safe fallback (the
shifted previous plan, else braking) with a status that says so -- :meth:`MPCTracker.solve` does not raise
on bad numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, overload

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from tprl_sumo.planning.vehicle import VehicleParams, step, wrap_angle
from tprl_sumo.sim.frenet import FrenetFrame

__all__ = [
    "MPCConfig",
    "MPCSolution",
    "MPCTracker",
    "reference_from_trajectory",
    "reference_from_path",
    "warm_up",
]

FloatArray = NDArray[np.float64]
NX, NU = 4, 2
_TWO_PI = 2.0 * math.pi
# Row layout of the stacked Jacobian (11, n) of `MPCTracker._jacobian`: d(x+, y+)/d psi, then d(x+, y+, psi+)/d v,
# / d a, / d delta. `_JAC_ROWS[e]` is the row of entry e of `MPCTracker._jac_pattern`.
_JAC_ROWS = np.array([0, 2, 5, 8, 1, 3, 6, 9, 4, 7, 10])
_SWAP_SIGN = np.array([[-1.0], [1.0]])  # [a; b][::-1] * _SWAP_SIGN = [-b; a]


def _const(value: float) -> FloatArray:
    """A read-only 0-d float64 array of ``value``: the per-solve arithmetic takes its constants this way because
    numpy 2 sends a Python float operand through its weak-scalar promotion (~0.3 us more per operation on the
    20-element rows here). The operand's value is the same float64, so every result is the same."""
    arr = np.array(float(value))
    arr.flags.writeable = False
    return arr


_ZERO, _HALF, _ONE, _TWO = _const(0.0), _const(0.5), _const(1.0), _const(2.0)
_SIXTH, _THIRD, _C30, _C120 = _const(1.0 / 6.0), _const(1.0 / 3.0), _const(30.0), _const(120.0)
_TINY = _const(1e-6)
_TWO_PI_0 = _const(_TWO_PI)
_SOLVERS = ("osqp", "daqp")


@dataclass
class MPCConfig:
    """Horizon, weights and solver settings of :class:`MPCTracker` (weights are per squared SI unit)."""

    horizon: int = 20
    """Number of prediction steps H."""
    dt: float = 0.1
    """Prediction step [s]; each predicted input is held this long."""
    control_period: float | None = None
    """Time between :meth:`MPCTracker.solve` calls [s]; ``None`` = ``dt``. Sets how far the previous
    solution is shifted for the warm start and, when shorter than ``dt``, the first steer-rate bound. When
    longer than ``dt``, play out ``MPCSolution.input_at(t)`` between solves instead of holding the first
    input."""
    w_lat: float = 400.0
    """Lateral (cross-reference) position error [1/m^2]."""
    w_lon: float = 40.0
    """Longitudinal (along-reference) position error [1/m^2]."""
    w_heading: float = 20.0
    """Heading error [1/rad^2]."""
    w_speed: float = 10.0
    """Speed error [s^2/m^2]."""
    w_accel: float = 1.0
    """Acceleration deviation from the reference's feed-forward [s^4/m^2]."""
    w_steer: float = 1.0
    """Steering deviation from the reference's feed-forward [1/rad^2]."""
    w_steer_rate: float = 0.05
    """Steering rate [s^2/rad^2]."""
    terminal_factor: float = 3.0
    """Multiplier of the state weights at the last stage."""
    eps_abs: float = 1e-4
    """OSQP absolute tolerance."""
    eps_rel: float = 1e-4
    """OSQP relative tolerance."""
    max_iter: int = 400
    """OSQP iteration cap; hitting it triggers the fallback."""
    polish: bool = False
    """OSQP solution polishing (off: it costs a second factorisation and the MPC does not need it)."""
    warm_start: bool = True
    """Warm-start OSQP from the shifted previous solution."""
    check_termination: int = 5
    """OSQP checks convergence every this many iterations."""
    time_limit: float = 0.0
    """OSQP wall-clock limit per solve [s]; 0 = none (tests must not depend on machine speed)."""
    max_nominal_dev: tuple[float, float] = (0.3, 0.5)
    """Largest (position [m], heading [rad]) gap between the state and the shifted previous solution for the
    latter to be the linearisation point; otherwise the reference is used."""
    solver: str = "daqp"
    """QP solver: ``"daqp"`` (the default: the condensed QP over the inputs alone -- states eliminated through
    the same linearised dynamics -- solved by DAQP's dual active-set method) or ``"osqp"`` (the sparse QP over
    states and inputs). ``eps_abs``, ``eps_rel``, ``polish``,
    ``check_termination`` and ``time_limit`` are OSQP's; DAQP takes ``max_iter`` as its iteration cap (active-set
    iterations) and solves to its own tolerances (~1e-6 on the constraints, the optimum exactly otherwise)."""

    #: how each setting follows the vehicle and net (tprl_sumo.scaling): weights per squared error of what the
    #: errors scale as, so that the balance of the cost terms is the same at every scale
    SCALING: ClassVar[dict[str, str | tuple[str, ...]]] = {
        "w_lat": "per_lane2", "w_lon": "per_travel2", "w_heading": "per_heading2", "w_speed": "per_travel2",
        "w_accel": "per_travel2", "max_nominal_dev": ("lane", "angle"),
    }
    UNSCALED: ClassVar[tuple[str, ...]] = (
        "horizon", "dt", "control_period", "w_steer", "w_steer_rate", "terminal_factor", "eps_abs", "eps_rel",
        "max_iter", "polish", "warm_start", "check_termination", "time_limit", "solver",
    )

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or self.horizon < 2:
            raise ValueError(f"MPCConfig.horizon must be an int >= 2, got {self.horizon!r}")
        if not (self.dt > 0.0 and math.isfinite(self.dt)):
            raise ValueError(f"MPCConfig.dt must be > 0 [s], got {self.dt!r}")
        if self.control_period is not None and not (self.control_period > 0.0):
            raise ValueError(f"MPCConfig.control_period must be > 0 [s] or None, got {self.control_period!r}")
        for name in ("w_lat", "w_lon", "w_heading", "w_speed", "w_accel", "w_steer", "w_steer_rate",
                     "terminal_factor"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"MPCConfig.{name} must be a finite number >= 0, got {value!r}")
        if self.w_accel <= 0.0 or self.w_steer + self.w_steer_rate <= 0.0:
            raise ValueError(
                "MPCConfig.w_accel and (w_steer + w_steer_rate) must be > 0 so the QP is strictly convex, "
                f"got w_accel={self.w_accel!r}, w_steer={self.w_steer!r}, w_steer_rate={self.w_steer_rate!r}"
            )
        for name in ("eps_abs", "eps_rel"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"MPCConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"MPCConfig.max_iter must be an int >= 1, got {self.max_iter!r}")
        if self.time_limit < 0.0:
            raise ValueError(f"MPCConfig.time_limit must be >= 0 [s], got {self.time_limit!r}")
        if self.solver not in _SOLVERS:
            raise ValueError(f"MPCConfig.solver must be one of {', '.join(map(repr, _SOLVERS))}, got {self.solver!r}")

    @property
    def period(self) -> float:
        """Effective control period [s]."""
        return self.dt if self.control_period is None else float(self.control_period)


@dataclass(frozen=True)
class MPCSolution:
    """Result of one :meth:`MPCTracker.solve`; apply ``accel``/``steer`` until the next solve."""

    accel: float
    """First acceleration to apply [m/s^2]."""
    steer: float
    """First steering angle to apply [rad]."""
    inputs: FloatArray = field(repr=False)
    """Planned inputs ``(H, 2)`` of ``[a, delta]``, ``inputs[k]`` held over ``[k dt, (k+1) dt)``."""
    states: FloatArray = field(repr=False)
    """Predicted states ``(H+1, 4)``, ``states[0]`` = the given state; heading continuous from it."""
    status: str
    """``'solved'``, ``'solved_inaccurate'``, or ``'fallback_shifted: <why>'`` / ``'fallback_brake: <why>'``."""
    solve_ms: float
    """Wall time of the call (assembly + solve) [ms]."""
    iterations: int
    """OSQP iterations (0 when OSQP was not run)."""
    dt: float = 0.1
    """Prediction step of ``inputs`` [s]."""

    def input_at(self, t: float) -> tuple[float, float]:
        """Planned ``(a, delta)`` at ``t`` [s] after the solve (the last one held beyond the horizon).

        Use it when the control period is longer than ``dt``: playing out the sequence is what the
        prediction assumed; holding the first input for longer is not.
        """
        k = min(max(int(t / self.dt + 1e-9), 0), len(self.inputs) - 1)
        return float(self.inputs[k, 0]), float(self.inputs[k, 1])

    @property
    def ok(self) -> bool:
        """True if OSQP produced the inputs (not a fallback)."""
        return not self.status.startswith("fallback")


def _unwrap_near(psi: FloatArray, psi0: float, out: FloatArray | None = None) -> FloatArray:
    """Headings made continuous (steps < pi), on the 2 pi branch whose first value is nearest ``psi0``.

    ``out`` may be ``psi`` itself (in place). (``np.rint`` is what ``np.round`` calls for 0 decimals, and
    ``np.add.accumulate`` is ``np.cumsum``, without their Python-level wrappers.)
    """
    d = np.empty_like(psi)
    d[0] = psi[0] + _TWO_PI * round((psi0 - psi[0]) / _TWO_PI)
    steps = psi[1:] - psi[:-1]
    d[1:] = steps - _TWO_PI_0 * np.rint(steps / _TWO_PI_0)
    return np.add.accumulate(d, out=out)


class MPCTracker:
    """LTV-MPC on the kinematic bicycle; one instance per ego, set up once, then :meth:`solve` per period."""

    def __init__(self, params: VehicleParams, config: MPCConfig | None = None) -> None:
        self.params = params
        self.config = config if config is not None else MPCConfig()
        cfg = self.config
        h = cfg.horizon
        self._h = h
        self._n = NX * (h + 1) + NU * h
        self._iu0 = NX * (h + 1)  # index of u_0[0] in z
        self._prev: tuple[FloatArray, FloatArray] | None = None  # last predicted states, inputs
        self._fallback_age = 0  # consecutive fallbacks since the last good solve
        self._qp: Any = None  # DAQP's workspace, a daqp.Model (solver "daqp"), else None
        self._build_common()
        if cfg.solver == "daqp":
            self._build_condensed()
        else:
            self._build_problem()

    # ------------------------------------------------------------------ set-up (once)
    @overload
    def _xi(self, k: int, i: int) -> int: ...
    @overload
    def _xi(self, k: NDArray[np.int_], i: int) -> NDArray[np.int_]: ...

    def _xi(self, k: int | NDArray[np.int_], i: int) -> NDArray[np.int_] | int:
        return NX * k + i

    @overload
    def _ui(self, k: int, j: int) -> int: ...
    @overload
    def _ui(self, k: NDArray[np.int_], j: int) -> NDArray[np.int_]: ...

    def _ui(self, k: int | NDArray[np.int_], j: int) -> NDArray[np.int_] | int:
        return self._iu0 + NU * k + j

    def _build_common(self) -> None:
        """Constants of the per-call arithmetic both QP forms share (linearisation, bounds, fallbacks)."""
        cfg, prm, h = self.config, self.params, self._h
        k1 = np.arange(1, h + 1)
        self._dt_factors = np.array([cfg.dt, 0.5 * cfg.dt * cfg.dt]).reshape(2, 1, 1)  # d s / d v, d s / d a
        self._u_lo = np.array([-prm.max_decel, -prm.max_steer])
        self._u_hi = np.array([prm.max_accel, prm.max_steer])
        self._v_brake = prm.max_decel * cfg.dt * k1  # speed comfortable braking removes by stage k
        self._rate_bound = self._first_rate_bound()
        # the per-solve constants as 0-d arrays (see _const)
        self._dt0, self._wb0 = _const(cfg.dt), _const(prm.wheelbase)
        self._w_diff0, self._v_max0 = _const(cfg.w_lon - cfg.w_lat), _const(prm.max_speed)

    def _build_problem(self) -> None:
        """Sparsity patterns, index maps into the CSC data, constant entries and bounds; OSQP setup."""
        cfg, prm, h = self.config, self.params, self._h
        ks = np.arange(h)
        k1 = np.arange(1, h + 1)

        # ---- objective P (upper triangle). Fixed values except the (x, y) 2x2 blocks per stage.
        p_rows: list[NDArray[np.int_]] = []
        p_cols: list[NDArray[np.int_]] = []
        p_vals: list[FloatArray] = []
        stage_w = np.ones(h)
        stage_w[-1] = cfg.terminal_factor
        ix, iy = self._xi(k1, 0), self._xi(k1, 1)
        # variable entries first, in a known order: (x,x), (x,y), (y,y) for k = 1..H
        p_rows += [ix, ix, iy]
        p_cols += [ix, iy, iy]
        p_vals += [np.ones(h), np.ones(h), np.ones(h)]  # placeholders (non-zero: pattern tags)
        n_var_p = 3 * h
        p_rows += [self._xi(k1, 2), self._xi(k1, 3)]
        p_cols += [self._xi(k1, 2), self._xi(k1, 3)]
        p_vals += [2.0 * cfg.w_heading * stage_w, 2.0 * cfg.w_speed * stage_w]
        ia, idl = self._ui(ks, 0), self._ui(ks, 1)
        w_rate = cfg.w_steer_rate / cfg.dt**2  # penalty per squared steer increment [1/rad^2]
        self._w_rate = w_rate
        # steer: w_steer (d_k - d_ref)^2 + w_rate sum_k (d_k - d_{k-1})^2 with d_{-1} = prev_steer
        diag_d = np.full(h, 2.0 * (cfg.w_steer + 2.0 * w_rate))
        diag_d[-1] = 2.0 * (cfg.w_steer + w_rate)
        p_rows += [ia, idl, idl[:-1]]
        p_cols += [ia, idl, idl[1:]]
        p_vals += [np.full(h, 2.0 * cfg.w_accel), diag_d, np.full(h - 1, -2.0 * w_rate)]
        rows, cols, vals = np.concatenate(p_rows), np.concatenate(p_cols), np.concatenate(p_vals)
        P, p_perm = self._csc_with_map(rows, cols, self._n, self._n)
        self._p_var_pos = np.argsort(p_perm)[:n_var_p]  # CSC positions of the variable entries
        self._Px = vals[p_perm].copy()
        self._w2 = 2.0 * stage_w  # stage factor of the (x, y) blocks
        self._w_lon_lat = np.array([cfg.w_lon, cfg.w_lat]).reshape(2, 1, 1)
        self._blocks = np.empty((3, h))  # scratch: the (x,x), (x,y), (y,y) entries, in _p_var_pos order

        # ---- constraints A. Row blocks: x0 (4) | dynamics (4H) | input box (2H) | steer rate (H) | speed (H)
        r_dyn0 = NX
        r_box0 = r_dyn0 + NX * h
        r_rate0 = r_box0 + NU * h
        r_v0 = r_rate0 + h
        m = r_v0 + h
        self._rows = (r_dyn0, r_box0, r_rate0, r_v0)
        a_rows: list[NDArray[np.int_]] = []
        a_cols: list[NDArray[np.int_]] = []
        a_vals: list[FloatArray] = []
        # variable dynamics entries, (H, 11) in this order (row i of x_{k+1}, column of x_k / u_k):
        # grouped by row so the affine offsets are three contiguous row sums (see solve)
        self._jac_pattern = [  # (state row i, 'x' or 'u', column j)
            (0, "x", 2), (0, "x", 3), (0, "u", 0), (0, "u", 1),
            (1, "x", 2), (1, "x", 3), (1, "u", 0), (1, "u", 1),
            (2, "x", 3), (2, "u", 0), (2, "u", 1),
        ]
        var_r = np.empty((h, len(self._jac_pattern)), dtype=np.int64)
        var_c = np.empty_like(var_r)
        for e, (i, kind, j) in enumerate(self._jac_pattern):
            var_r[:, e] = r_dyn0 + NX * ks + i
            var_c[:, e] = self._xi(ks, j) if kind == "x" else self._ui(ks, j)
        a_rows.append(var_r.ravel())
        a_cols.append(var_c.ravel())
        a_vals.append(np.ones(var_r.size))
        n_var_a = var_r.size
        # constant parts: x_0 identity; +I on x_{k+1}; -1 on x_k diagonal; -dt on v_k <- a_k
        a_rows.append(np.arange(NX))
        a_cols.append(np.arange(NX))
        a_vals.append(np.ones(NX))
        for i in range(NX):
            a_rows += [r_dyn0 + NX * ks + i, r_dyn0 + NX * ks + i]
            a_cols += [self._xi(ks + 1, i), self._xi(ks, i)]
            a_vals += [np.ones(h), -np.ones(h)]
        a_rows.append(r_dyn0 + NX * ks + 3)
        a_cols.append(self._ui(ks, 0))
        a_vals.append(np.full(h, -cfg.dt))
        # input box
        a_rows += [r_box0 + NU * ks, r_box0 + NU * ks + 1]
        a_cols += [ia, idl]
        a_vals += [np.ones(h), np.ones(h)]
        # steer rate: row k = d_k - d_{k-1} (row 0 = d_0 alone, bounded around prev_steer)
        a_rows += [r_rate0 + ks, r_rate0 + ks[1:]]
        a_cols += [idl, idl[:-1]]
        a_vals += [np.ones(h), -np.ones(h - 1)]
        # speed v_1..v_H
        a_rows.append(r_v0 + ks)
        a_cols.append(self._xi(k1, 3))
        a_vals.append(np.ones(h))
        rows, cols, vals = np.concatenate(a_rows), np.concatenate(a_cols), np.concatenate(a_vals)
        A, a_perm = self._csc_with_map(rows, cols, m, self._n)
        self._a_var_pos = np.argsort(a_perm)[:n_var_a]
        self._Ax = vals[a_perm].copy()
        # the same positions for the stacked Jacobian (11, H) of _jacobian: row _JAC_ROWS[e] is entry e
        self._a_jac_pos = np.empty((len(self._jac_pattern), h), dtype=np.int64)
        self._a_jac_pos[_JAC_ROWS] = self._a_var_pos.reshape(h, -1).T
        self._pattern = {"P": (P.indices.copy(), P.indptr.copy()), "A": (A.indices.copy(), A.indptr.copy())}

        # ---- constant bounds
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        box_lo = np.tile([-prm.max_decel, -prm.max_steer], h)
        box_hi = np.tile([prm.max_accel, prm.max_steer], h)
        self._l[r_box0:r_rate0], self._u[r_box0:r_rate0] = box_lo, box_hi
        dd = prm.max_steer_rate * cfg.dt
        self._l[r_rate0 + 1:r_v0], self._u[r_rate0 + 1:r_v0] = -dd, dd
        self._l[r_v0:] = 0.0
        self._u[r_v0:] = prm.max_speed
        self._q = np.zeros(self._n)
        # linear-cost factors: q = factor * reference value
        self._q_psi_v = -2.0 * np.column_stack([cfg.w_heading * stage_w, cfg.w_speed * stage_w])
        self._q_u = np.array([-2.0 * cfg.w_accel, -2.0 * cfg.w_steer])
        # views into _l, _u, _q written by every solve (made once: a slice and a reshape cost as much as the
        # arithmetic on these 20-element rows)
        self._off = self._l[r_dyn0:r_box0].reshape(h, NX).T  # (4, H) dynamics offsets
        self._lo_dyn, self._hi_dyn = self._l[r_dyn0:r_box0], self._u[r_dyn0:r_box0]
        self._hi_v = self._u[r_v0:]
        qx = self._q[NX:self._iu0].reshape(h, NX)
        self._q_xy_t, self._q_psi_v_out = qx[:, :2].T, qx[:, 2:]
        self._q_in = self._q[self._iu0:].reshape(h, NU)

        # Set up with a representative nominal (straight, half speed, slight steer) so every numeric entry
        # is meaningful for OSQP's scaling; the first solve overwrites all of them.
        nominal_x = np.zeros((h, NX))
        nominal_x[:, 3] = 0.5 * prm.max_speed
        nominal_x[:, 0] = nominal_x[:, 3] * cfg.dt * ks
        nominal_u = np.zeros((h, NU))
        nominal_u[:, 1] = 0.01
        jac, _ = self._linearise(nominal_x, nominal_u)
        self._Ax[self._a_var_pos] = -jac.ravel()
        self._Px[self._p_var_pos] = self._pos_blocks(np.zeros(h)).ravel()
        P.data[:] = self._Px
        A.data[:] = self._Ax
        settings: dict[str, object] = dict(
            eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter, polishing=cfg.polish,
            warm_starting=cfg.warm_start, check_termination=cfg.check_termination, verbose=False,
        )
        if cfg.time_limit > 0.0:  # OSQP rejects 0; its default is "no limit"
            settings["time_limit"] = cfg.time_limit
        self._solver = osqp.OSQP()
        self._solver.setup(P, self._q, A, self._l, self._u, **settings)
        # OSQP's extension object under the Python wrapper: solve() calls it directly with what the wrapper's
        # update/warm_start/solve would pass (l, u clipped to +-OSQP_INFTY), skipping the wrapper's per-call
        # bookkeeping (the adjoint-derivative cache, an info namespace). None: the public API (another OSQP).
        ext = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, k) for k in needed) else None
        self._inf = float(self._solver.constant("OSQP_INFTY"))
        self._inf_lo, self._inf_hi = _const(-self._inf), _const(self._inf)

    @staticmethod
    def _csc_with_map(rows: NDArray[np.int_], cols: NDArray[np.int_], m: int, n: int
                      ) -> tuple[sp.csc_matrix, NDArray[np.int_]]:
        """CSC matrix of the pattern and ``perm`` with ``csc.data == coo_values[perm]``.

        The entries are tagged 1..nnz before conversion, so the tags read back from the CSC data are the
        permutation; explicit zeros stay in the pattern (OSQP's update needs a fixed nnz).
        """
        tags = np.arange(1, rows.size + 1, dtype=float)
        mat = sp.coo_matrix((tags, (rows, cols)), shape=(m, n)).tocsc()
        mat.sort_indices()
        if mat.nnz != rows.size:
            raise AssertionError("duplicate entries in the MPC sparsity pattern")  # a bug in this module
        perm = mat.data.astype(np.int64) - 1
        return mat, perm

    # ------------------------------------------------------------------ per call
    def _jacobian(self, xs: FloatArray, us: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Stacked Jacobian entries ``(11, n)`` and state increments ``(4, n)`` along a nominal ``(n, 4)``, ``(n, 2)``.

        Discrete map of :func:`~tprl_sumo.planning.vehicle.step` without the stop clamp (the QP keeps
        ``v >= 0``): ``s = v dt + a dt^2/2``, ``kappa = tan(delta)/L``, ``th = kappa s / 2``,
        ``x+ = x + s g(th) cos(psi + th)``, ``y+ = y + s g(th) sin(psi + th)``, ``psi+ = psi + 2 th``,
        ``v+ = v + a dt`` with ``g = sin(th)/th``. Jacobian rows (``_JAC_ROWS``): d(x+, y+)/d psi, d(x+, y+, psi+)/d v,
        /d a, /d delta; increments: ``[s g cos, s g sin, 2 th, a dt]`` (next state = state + increment).
        Rows that share a formula are computed by one stacked operation; every entry takes the same
        floating-point operations in the same order as the per-row formula in its comment (exactly those values).
        """
        dt, wb = self._dt0, self._wb0
        n = xs.shape[0]
        psi, v = xs[:, 2], xs[:, 3]
        a, d = us[:, 0], us[:, 1]
        s = v * dt + _HALF * a * dt * dt
        tan_d = np.tan(d)
        w = np.empty((3, n))  # [d x+/d s, d y+/d s, kappa]
        kap = np.divide(tan_d, wb, out=w[2])
        th = _HALF * kap * s
        th2 = th * th
        if float(np.maximum.reduce(np.abs(th))) < 0.2:  # always, for the model cars: |th| <= 0.09 at max steer, 1 m/s
            g = _ONE - th2 * (_SIXTH - th2 / _C120)  # 1 - th2 (1/6 - th2/120) = sin(th)/th, error < 2e-8
            dg = th * (th2 / _C30 - _THIRD)  # th (th2/30 - 1/3) = g'(th), error < 4e-7
        else:
            small = np.abs(th) < 1e-4
            th_safe = np.where(small, 1.0, th)
            g = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th_safe)
            dg = np.where(small, -th / 3.0, (np.cos(th) - g) / th_safe)
        cs = np.empty((2, n))  # [c, sn] = cos, sin of psi + th
        mid = psi + th
        np.cos(mid, out=cs[0])
        np.sin(mid, out=cs[1])
        gcs = g * cs  # [g c, g sn]
        dth = np.empty((3, n))  # [d x+/d th, d y+/d th, 2 = d psi+/d th]
        np.multiply(s, dg * cs + gcs[::-1] * _SWAP_SIGN, out=dth[:2])  # s (dg c - g sn), s (dg sn + g c)
        np.add(gcs, dth[:2] * _HALF * kap, out=w[:2])  # g c + dth_x 0.5 kap, g sn + dth_y 0.5 kap
        dth[2] = 2.0
        dk_th = _HALF * s * (_ONE + tan_d * tan_d) / wb  # 0.5 s (1 + tan^2) / L = d th / d delta
        jac = np.empty((11, n))
        inc = np.empty((4, n))
        np.multiply(s * g, cs, out=inc[:2])  # sg c, sg sn
        np.multiply(inc[1::-1], _SWAP_SIGN, out=jac[:2])  # x+/psi = -sg sn, y+/psi = sg c
        np.multiply(w, self._dt_factors, out=jac[2:8].reshape(2, 3, n))  # /v = w dt, /a = w dt^2/2
        np.multiply(dth, dk_th, out=jac[8:])  # /delta = dth_x dk_th, dth_y dk_th, 2 dk_th
        np.multiply(th, _TWO, out=inc[2])
        np.multiply(a, dt, out=inc[3])
        return jac, inc

    def _linearise(self, xs: FloatArray, us: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Jacobian entries ``(H, 11)`` (order of ``_jac_pattern``) and exact next states ``(H, 4)``.

        The per-stage view of :meth:`_jacobian` (same numbers), for the set-up and the model's tests.
        """
        jac, inc = self._jacobian(xs, us)
        return jac[_JAC_ROWS].T.copy(), xs + inc.T

    def _pos_blocks(self, psi_ref: FloatArray) -> FloatArray:
        """P entries ``(3, H)`` = 2 R^T diag(w_lon, w_lat) R per stage: (x,x), (x,y), (y,y).

        Per stage ``w = 2 stage_w``: ``w (w_lon c c + w_lat s s)``, ``w ((w_lon - w_lat) c s)``,
        ``w (w_lon s s + w_lat c c)`` (the products left to right). Returns the tracker's scratch array.
        """
        cs = np.empty((2, len(psi_ref)))
        np.cos(psi_ref, out=cs[0])
        np.sin(psi_ref, out=cs[1])
        kk = self._w_lon_lat * cs  # [[w_lon c, w_lon s], [w_lat c, w_lat s]]
        kk *= cs  # [[w_lon c c, w_lon s s], [w_lat c c, w_lat s s]]
        out = self._blocks
        diag = out[::2]  # (x,x), (y,y)
        np.add(kk[0], kk[1, ::-1], out=diag)
        np.multiply(self._w2, diag, out=diag)
        np.multiply(self._w_diff0 * cs[0], cs[1], out=out[1])
        np.multiply(self._w2, out[1], out=out[1])
        return out

    def _first_rate_bound(self) -> float:
        """Largest steer change from ``prev_steer`` to the first input [rad].

        The first input is held for ``min(control_period, dt)`` before the steering next changes (the next
        solve, or ``inputs[1]`` when the sequence is played out), so that is the time the rate applies over.
        """
        return self.params.max_steer_rate * min(self.config.period, self.config.dt)

    def reset(self) -> None:
        """Forget the previous solution (new episode, teleport): the next solve linearises about the reference."""
        self._prev = None
        self._fallback_age = 0

    def _reference_inputs(self, ref: FloatArray) -> FloatArray:
        """Feed-forward ``[a, delta]`` ``(H, 2)`` implied by consecutive reference samples."""
        dr = ref[1:] - ref[:-1]
        ds = np.hypot(dr[:, 0], dr[:, 1])
        kap = np.where(ds > _TINY, dr[:, 2] / np.maximum(ds, _TINY), _ZERO)
        u = np.empty((self._h, NU))
        np.divide(dr[:, 3], self._dt0, out=u[:, 0])
        np.arctan(self._wb0 * kap, out=u[:, 1])
        # (np.minimum/np.maximum: np.clip costs ~5x more on tiny arrays)
        np.minimum(np.maximum(u, self._u_lo, out=u), self._u_hi, out=u)
        return u

    def _shifted_previous(self, psi0: float) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """Previous predicted states ``(H+1, 4)`` and inputs ``(H, 2)`` shifted by one control period.

        Both are views into the third array, ``z`` = ``[states.ravel(), inputs.ravel()]`` (the QP's variable
        order, i.e. OSQP's warm start), new on every call.
        """
        if self._prev is None:
            return None
        states, inputs = self._prev
        h = self._h
        shift = self.config.period / self.config.dt
        z = np.empty(self._n)
        xs = z[:self._iu0].reshape(h + 1, NX)
        us = z[self._iu0:].reshape(h, NU)
        # extend by one linearly extrapolated state (only a linearisation point: exactness not needed)
        if shift == 1.0:  # the usual case, control period = dt
            xs[:h] = states[1:]
            np.subtract(_TWO * states[-1], states[-2], out=xs[h])
            us[:h - 1] = inputs[1:]
            us[h - 1] = inputs[-1]
        else:
            ext_s = np.concatenate([states, 2.0 * states[-1:] - states[-2:-1]])
            ext_u = np.concatenate([inputs, inputs[-1:]])
            t = np.arange(h + 1) + shift
            i0 = np.minimum(np.floor(t).astype(np.int64), h)
            frac = (t - i0)[:, None]
            i1 = np.minimum(i0 + 1, h + 1)
            xs[:] = (1.0 - frac) * ext_s[i0] + frac * ext_s[i1]
            us[:] = ext_u[i0[:h]]
        # bring the headings to the branch of the current state
        turns = round((psi0 - xs[0, 2]) / _TWO_PI)
        if turns:
            xs[:, 2] += _TWO_PI * turns
        return xs, us, z

    def _nominal(self, x0: FloatArray, ref: FloatArray, origin: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None]:
        """Feed-forward inputs and the linearisation point of one solve: ``(u_ref, xs_nom, us_nom, z)``.

        Unwraps ``ref``'s headings in place onto the state's branch first. The nominal is the previous solution
        shifted by one period (``z``: both in the sparse QP's variable order, OSQP's warm start) when there is
        one close enough to ``x0``, else the reference and its feed-forward (``z`` None).
        """
        cfg = self.config
        # heading continuity: unwrap the reference, then put it on the state's branch
        _unwrap_near(ref[:, 2], x0[2], out=ref[:, 2])
        u_ref = self._reference_inputs(ref)

        # nominal trajectory for the linearisation
        shifted = self._shifted_previous(x0[2]) if cfg.warm_start else None
        if shifted is not None:
            shifted[0][:, :2] -= origin  # the previous solution is kept in world coordinates
            dev_p, dev_psi = cfg.max_nominal_dev
            gap = shifted[0][0] - x0
            if math.hypot(gap[0], gap[1]) > dev_p or abs(gap[2]) > dev_psi:
                shifted = None
        if shifted is not None:
            return u_ref, shifted[0], shifted[1], shifted[2]
        return u_ref, ref, u_ref, None

    def _assemble(self, x0: FloatArray, ref: FloatArray, prev: float, origin: FloatArray) -> FloatArray | None:
        """Write the QP of one solve into the fixed-pattern data ``_q``, ``_l``, ``_u``, ``_Px``, ``_Ax``.

        ``x0`` (speed already >= 0), ``ref`` (a private copy: its headings are unwrapped in place) and
        ``prev`` (clamped) as :meth:`solve` prepared them, positions relative to ``origin`` [m] (the state's
        position in the world). Returns OSQP's warm start (``None``: none).
        """
        cfg, h = self.config, self._h
        u_ref, xs_nom, us_nom, z_warm = self._nominal(x0, ref, origin)
        if z_warm is None and cfg.warm_start:
            # OSQP's own warm start would be the last solution, possibly far away (reset, teleport)
            z_warm = np.concatenate([ref.ravel(), u_ref.ravel()])
        xs_nom = xs_nom[:h]
        jac, inc = self._jacobian(xs_nom, us_nom)

        # dynamics rows: x_{k+1} - A_k x_k - B_k u_k = f(xbar_k, ubar_k) - A_k xbar_k - B_k ubar_k
        # (the identity part of A_k and the constant v+ = v + a dt row are folded in): per stage
        # off = (xbar + inc) - xbar - sum_e jac_e * source_e, the sum as numpy's reduceat adds a row of the
        # (H, 11) layout: first + ((second + third) + fourth) for x+ and y+, first + (second + third) for psi+
        lo, hi = self._l, self._u
        r_rate0 = self._rows[2]
        xbar = xs_nom.T
        off = self._off  # (4, H) view of lo: written in place
        np.add(xbar, inc, out=off)
        off -= xbar
        t_v = jac[2:5] * xbar[3]  # (x+, y+, psi+) / v times v
        t_ad = jac[5:].reshape(2, 3, h) * us_nom.T[:, None, :]  # / a times a, / delta times delta
        t_xy = t_v[:2] + t_ad[0, :2]
        t_xy += t_ad[1, :2]
        t_xy += jac[:2] * xbar[2]
        off[:2] -= t_xy
        off[2] -= t_v[2] + (t_ad[0, 2] + t_ad[1, 2])
        off[3] -= inc[3]
        np.negative(jac, out=jac)
        self._Ax[self._a_jac_pos] = jac

        lo[:NX] = x0
        hi[:NX] = x0
        self._hi_dyn[:] = self._lo_dyn
        dd0 = self._rate_bound
        lo[r_rate0] = prev - dd0
        hi[r_rate0] = prev + dd0
        # above max_speed (e.g. handed over fast), allow what comfortable braking can reach
        np.maximum(self._v_max0, x0[3] - self._v_brake, out=self._hi_v)

        # cost: stage k = 1..H on x_k, inputs on u_k
        pr = ref[1:]
        blocks = self._pos_blocks(pr[:, 2])
        self._Px[self._p_var_pos] = blocks.ravel()
        # -(b_xx x + b_xy y), -(b_xy x + b_yy y)
        np.negative(blocks[:2] * pr[:, 0] + blocks[1:] * pr[:, 1], out=self._q_xy_t)
        np.multiply(self._q_psi_v, pr[:, 2:], out=self._q_psi_v_out)
        np.multiply(self._q_u, u_ref, out=self._q_in)
        self._q[self._iu0 + 1] -= 2.0 * self._w_rate * prev
        return z_warm

    def solve(self, state: ArrayLike, reference: ArrayLike, prev_steer: float = 0.0) -> MPCSolution:
        """Optimal inputs from ``state`` [x, y, psi, v] tracking ``reference`` ``(H+1, 4)``.

        ``reference[k]`` is the desired rear-axle state at ``t0 + k dt`` (``reference[0]`` at now); its
        headings are unwrapped relative to the state's, so references crossing +-pi are fine.
        ``prev_steer`` [rad] is the steering angle applied right now (for the steer-rate limit).
        Raises ``ValueError`` only for wrong shapes (a programming error); bad numbers give a fallback.
        """
        t_start = time.perf_counter()
        prm, h = self.params, self._h
        x0 = np.array(state, dtype=float).reshape(-1)
        ref = np.array(reference, dtype=float)
        if x0.shape != (NX,):
            raise ValueError(f"state must have shape (4,) [x, y, psi, v], got {np.shape(state)!r}")
        if ref.shape != (h + 1, NX):
            raise ValueError(f"reference must have shape (H+1, 4) = ({h + 1}, 4), got {ref.shape!r}")
        prev = float(prev_steer)
        prev = min(max(prev, -prm.max_steer), prm.max_steer) if math.isfinite(prev) else 0.0
        # any nan/inf makes the sum non-finite (the ufunc reductions are what .sum() / .all() / .max() call,
        # without their Python-level wrappers)
        if not math.isfinite(float(np.add.reduce(x0)) + float(np.add.reduce(ref, axis=None))):
            return self._fallback(x0, prev, "non-finite state or reference", t_start)
        x0[3] = max(x0[3], 0.0)
        # The QP is posed relative to the vehicle: OSQP's relative tolerance scales with the cost's linear term,
        # which in world coordinates grows with the distance from the map's origin (and with it the error the
        # solver accepts: at full scale, metres along the reference).
        origin = x0[:2].copy()
        x_rel = x0.copy()
        x_rel[:2] = 0.0
        ref[:, :2] -= origin
        if self._qp is not None:
            return self._solve_condensed(x0, x_rel, ref, prev, origin, t_start)
        z_warm = self._assemble(x_rel, ref, prev, origin)

        ext = self._ext
        if ext is not None:  # what OSQP.update / warm_start / solve(raise_error=False) hand to the extension
            lo, hi = self._l, self._u
            np.maximum(lo, self._inf_lo, out=lo)  # a no-op unless a bound is beyond OSQP_INFTY
            np.minimum(hi, self._inf_hi, out=hi)
            ext.update_data_vec(q=self._q, l=lo, u=hi)
            ext.update_data_mat(P_x=self._Px, P_i=None, A_x=self._Ax, A_i=None)
            if z_warm is not None:
                ext.warm_start(z_warm, None)
            try:
                ext.solve()
            except Exception as exc:  # the control loop must never die on a solver error
                return self._fallback(x0, prev, f"OSQP raised {type(exc).__name__}: {exc}", t_start)
            info = ext.info
            status, iters, z = str(info.status), int(info.iter), ext.solution.x
        else:
            solver = self._solver
            solver.update(q=self._q, l=self._l, u=self._u, Px=self._Px, Ax=self._Ax)
            if z_warm is not None:
                solver.warm_start(x=z_warm)
            try:
                res = solver.solve(raise_error=False)
            except Exception as exc:  # the control loop must never die on a solver error
                return self._fallback(x0, prev, f"OSQP raised {type(exc).__name__}: {exc}", t_start)
            status, iters, z = str(res.info.status), int(res.info.iter), res.x
        if status not in ("solved", "solved inaccurate") or z is None or not np.logical_and.reduce(np.isfinite(z)):
            return self._fallback(x0, prev, f"OSQP status '{status}'", t_start, iters)
        states = z[:self._iu0].reshape(h + 1, NX).copy()
        inputs = z[self._iu0:].reshape(h, NU).copy()
        return self._accept(x0, states, inputs, prev, origin, "solved" if status == "solved" else "solved_inaccurate",
                            iters, t_start)

    def _accept(self, x0: FloatArray, states: FloatArray, inputs: FloatArray, prev: float, origin: FloatArray,
                status: str, iters: int, t_start: float) -> MPCSolution:
        """The solution of a successful solve from the solver's ``states`` ``(H+1, 4)`` (relative to
        ``origin``) and ``inputs`` ``(H, 2)`` (both private copies, changed in place)."""
        cfg, prm = self.config, self.params
        # the solver meets the constraints to its tolerance: clip so the applied input is strictly within the limits
        np.minimum(np.maximum(inputs, self._u_lo, out=inputs), self._u_hi, out=inputs)
        dd0 = self._rate_bound
        inputs[0, 1] = min(max(inputs[0, 1], prev - dd0), prev + dd0)
        # exact speed limit while the first input is held (v = v0 + a T is linear: a plain bound on a)
        hold = min(cfg.period, cfg.dt)
        inputs[0, 0] = min(inputs[0, 0], max(-prm.max_decel, (prm.max_speed - x0[3]) / hold))
        states[:, :2] += origin
        states[0] = x0
        np.maximum(states[:, 3], _ZERO, out=states[:, 3])  # v >= 0 holds to the solver's tolerance; make it exact
        return self._solved(states, inputs, status, iters, t_start)

    def _solved(self, states: FloatArray, inputs: FloatArray, status: str, iters: int,
                t_start: float) -> MPCSolution:
        """Keep a finished solve's ``states`` (world coordinates) and clipped ``inputs`` as the next warm start
        and return them."""
        self._prev = (states, inputs)
        self._fallback_age = 0
        return MPCSolution(
            accel=float(inputs[0, 0]), steer=float(inputs[0, 1]), inputs=inputs, states=states, status=status,
            solve_ms=(time.perf_counter() - t_start) * 1e3, iterations=iters, dt=self.config.dt,
        )

    # ------------------------------------------------------------------ condensed QP, solved by DAQP
    def _build_condensed(self) -> None:
        """Constant parts of the condensed QP over the inputs ``u = [a_0..a_{H-1}, d_0..d_{H-1}]``; DAQP set-up.

        The states follow from the inputs through the linearised dynamics, ``x_k = S_k [u; 1]``: ``S``
        ``(4, H+1, 2H+1)`` holds the sensitivities to the inputs and, in its last column, the affine part (the
        response to ``u = 0``, with ``x_0``). The speed row is ``v_k = v_0 + dt sum_{j<k} a_j`` (its input part
        is constant); heading and position are running sums of per-stage increments, each the Jacobian-weighted
        rows of the states it depends on plus the stage's direct terms (``d/d a_m``, ``d/d d_m``, the offset),
        see :meth:`_solve_condensed`. Constant here: the input part of ``S_v``, the input cost, the constraint
        matrix (steer-rate rows and the speed rows ``S_v`` over the accelerations) and the input boxes.
        """
        try:
            import daqp
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError("MPCConfig(solver='daqp') needs the 'daqp' package (pip install daqp)") from exc
        cfg, prm, h = self.config, self.params, self._h
        n = NU * h
        stage_w = np.ones(h)
        stage_w[-1] = cfg.terminal_factor
        w_rate = cfg.w_steer_rate / cfg.dt**2
        self._w_rate = w_rate
        sens = np.zeros((NX, h + 1, n + 1))
        sens[3, :, :h] = np.tril(np.full((h + 1, h), cfg.dt), -1)  # d v_k / d a_j = dt for j < k
        self._sens = sens
        self._direct = np.zeros((3, h, n + 1))  # direct terms of the x, y, psi increments (zero elsewhere)
        self._direct_flat = self._direct.reshape(3, -1)
        self._direct_vals = np.empty((3, 3 * h))
        ks = np.arange(h)
        # flat positions of (stage m, a_m), (stage m, d_m), (stage m, affine column) in an (H, 2H+1) array
        self._direct_pos = np.concatenate([ks * (n + 1) + ks, ks * (n + 1) + h + ks, ks * (n + 1) + n])
        # cost over the stages k = 1..H: sum_k |E_k [u; 1]|^2 = 0.5 u' (E'E)_uu u + (E'E)_u1' u + const, E the
        # errors along / across the reference, in heading and in speed, weighted by sqrt(2 w stage_w)
        self._sq_pos = np.sqrt(2.0 * np.array([[cfg.w_lon], [cfg.w_lat]]) * stage_w)  # (2, H)
        self._sq_psi_v = np.sqrt(2.0 * np.array([[cfg.w_heading], [cfg.w_speed]]) * stage_w)[:, :, None]
        self._E = np.empty((NX, h, n + 1))
        self._E2 = self._E.reshape(NX * h, n + 1)
        self._cs = np.empty((2, h))
        self._hess_aug = np.empty((n + 1, n + 1))
        self._hess = np.empty((n, n))
        self._grad = np.empty(n)
        self._u_aug = np.ones(n + 1)
        h_const = np.zeros((n, n))  # the input cost
        h_const[:h, :h] = 2.0 * cfg.w_accel * np.eye(h)
        diag_d = np.full(h, 2.0 * (cfg.w_steer + 2.0 * w_rate))
        diag_d[-1] = 2.0 * (cfg.w_steer + w_rate)
        h_const[h:, h:] = np.diag(diag_d) + np.diag(np.full(h - 1, -2.0 * w_rate), 1) \
            + np.diag(np.full(h - 1, -2.0 * w_rate), -1)
        self._h_const = h_const
        self._q_u_col = np.array([[-2.0 * cfg.w_accel], [-2.0 * cfg.w_steer]])
        # constraints: simple bounds on u (the first 2H), then H-1 steer-rate rows, then H speed rows
        a_rows = np.zeros((2 * h - 1, n))
        j = np.arange(1, h)
        a_rows[j - 1, h + j] = 1.0
        a_rows[j - 1, h + j - 1] = -1.0
        a_rows[h - 1:, :h] = sens[3, 1:, :h]
        m = n + a_rows.shape[0]
        self._bu, self._bl = np.empty(m), np.empty(m)
        self._bu[:h], self._bl[:h] = prm.max_accel, -prm.max_decel
        self._bu[h:n], self._bl[h:n] = prm.max_steer, -prm.max_steer
        dd = prm.max_steer_rate * cfg.dt
        self._bu[n:n + h - 1], self._bl[n:n + h - 1] = dd, -dd
        self._r_v = n + h - 1  # first speed row
        self._bu[self._r_v:], self._bl[self._r_v:] = prm.max_speed, 0.0
        self._box = (float(prm.max_steer), float(-prm.max_steer))
        self._sense0 = np.zeros(m, dtype=np.intc)
        model = daqp.Model()
        model.settings = {"iter_limit": cfg.max_iter}
        flag, _ = model.setup(h_const + np.eye(n), np.zeros(n), a_rows, self._bu.copy(), self._bl.copy(),
                              self._sense0.copy())
        if flag < 0:  # a bug in this module (the Hessian is positive definite)
            raise AssertionError(f"DAQP set-up of the condensed MPC failed (exitflag {flag})")
        self._qp = model
        self._build_kernels()

    def _build_kernels(self) -> None:
        """The numba kernels of the condensed path and their constant arrays (``_nb`` None: numba is not installed,
        the numpy version :meth:`_solve_condensed_numpy` runs instead)."""
        try:
            from tprl_sumo.planning import _mpc_numba as nb
        except ImportError:  # pragma: no cover - depends on the environment
            self._nb: Any = None
            return
        cfg, prm, h = self.config, self.params, self._h
        n = NU * h
        consts = {
            "dt": cfg.dt, "wheelbase": prm.wheelbase, "half_dt2": float(self._dt_factors[1, 0, 0]),
            "u_lo_a": self._u_lo[0], "u_lo_d": self._u_lo[1], "u_hi_a": self._u_hi[0], "u_hi_d": self._u_hi[1],
            "dev_p": cfg.max_nominal_dev[0], "dev_psi": cfg.max_nominal_dev[1], "two_w_rate": 2.0 * self._w_rate,
            "q_a": self._q_u_col[0, 0], "q_d": self._q_u_col[1, 0], "rate_bound": self._rate_bound,
            "hi_s": self._box[0], "lo_s": self._box[1], "v_max": prm.max_speed, "shift": cfg.period / cfg.dt,
            "max_decel": prm.max_decel, "hold": min(cfg.period, cfg.dt),
        }
        self._nb_prm = np.array([consts[k] for k in nb.PRM_FIELDS], dtype=float)
        arr = np.zeros((5 + n, n))
        arr[:2, :h] = self._sq_pos
        arr[2:4, :h] = self._sq_psi_v[:, :, 0]
        arr[4, :h] = self._v_brake
        arr[5:] = self._h_const
        self._nb_arr = arr
        self._nb_E = np.empty((NX * h, n + 1))
        self._nb_work = np.empty((max(h + 1, 15), h + 8))
        self._nb_none = (np.zeros((h + 1, NX)), np.zeros((h, NU)))  # stands in for the previous solution
        self._nb = nb

    def _solve_condensed(self, x0: FloatArray, x_rel: FloatArray, ref: FloatArray, prev: float,
                         origin: FloatArray, t_start: float) -> MPCSolution:
        """One solve of the condensed QP (``MPCConfig.solver == "daqp"``) by the numba kernels of
        :mod:`tprl_sumo.planning._mpc_numba` (the arithmetic of :meth:`_solve_condensed_numpy`, to the last bits);
        DAQP's update and solve are called from here."""
        nb = self._nb
        if nb is None:
            return self._solve_condensed_numpy(x0, x_rel, ref, prev, origin, t_start)
        h = self._h
        has_prev = self.config.warm_start and self._prev is not None
        prev_states, prev_inputs = self._prev if has_prev else self._nb_none  # type: ignore[misc]
        if nb.condensed_qp(x_rel, ref, prev, has_prev, prev_states, prev_inputs, origin, self._nb_prm, self._nb_arr,
                           self._sens, self._hess_aug, self._hess, self._grad, self._bu, self._bl, self._nb_E,
                           self._nb_work):
            return self._fallback(x0, prev, "non-finite condensed QP", t_start)
        got = self._daqp_solve(x0, prev, t_start)
        if isinstance(got, MPCSolution):
            return got
        u, iters = got
        states, inputs = np.empty((h + 1, NX)), np.empty((h, NU))
        nb.condensed_solution(self._sens, u, x0, origin, prev, self._nb_prm, states, inputs)
        return self._solved(states, inputs, "solved", iters, t_start)

    def _daqp_solve(self, x0: FloatArray, prev: float, t_start: float) -> MPCSolution | tuple[FloatArray, int]:
        """DAQP's update and solve of the condensed QP in ``_hess``, ``_grad``, ``_bu``, ``_bl``: ``(u, iterations)``,
        or the fallback solution when DAQP fails."""
        model = self._qp
        try:
            if self.config.warm_start:
                flag = model.update(H=self._hess, f=self._grad, bupper=self._bu, blower=self._bl)
            else:  # no hot start either: an empty working set
                flag = model.update(H=self._hess, f=self._grad, bupper=self._bu, blower=self._bl, sense=self._sense0)
            if flag < 0:
                return self._fallback(x0, prev, f"DAQP update exitflag {flag} ({_daqp_flag(flag)})", t_start)
            u, _, flag, info = model.solve()
        except Exception as exc:  # the control loop must never die on a solver error
            return self._fallback(x0, prev, f"DAQP raised {type(exc).__name__}: {exc}", t_start)
        iters = int(info["iterations"])
        if flag < 1:
            return self._fallback(x0, prev, f"DAQP exitflag {flag} ({_daqp_flag(flag)})", t_start, iters)
        if not np.logical_and.reduce(np.isfinite(u)):
            return self._fallback(x0, prev, "DAQP returned non-finite inputs", t_start, iters)
        return u, iters

    def _solve_condensed_numpy(self, x0: FloatArray, x_rel: FloatArray, ref: FloatArray, prev: float,
                               origin: FloatArray, t_start: float) -> MPCSolution:
        """One solve of the condensed QP (``MPCConfig.solver == "daqp"``); arguments as :meth:`_assemble`'s plus
        the world state ``x0`` (for the fallback and the solution) and ``t_start``.

        Same nominal, linearisation, cost and constraints as the sparse QP; the states are eliminated by the
        forward recursion ``x_{k+1} = x_k + J_k [psi_k, v_k, a_k, d_k] + c_k`` (``c_k`` the affine offset, as
        the sparse QP's dynamics rows), the input boxes are DAQP's simple bounds, the first steer-rate bound is
        folded into the box of ``d_0``. DAQP keeps its working set from the previous solve (a hot start).
        """
        h = self._h
        n = NU * h
        u_ref, xs_nom, us_nom, _ = self._nominal(x_rel, ref, origin)
        xbar = xs_nom[:h].T
        jac, inc = self._jacobian(xs_nom[:h], us_nom)
        # direct terms per stage: d/d a_m, d/d d_m of (x, y, psi)+, then the affine offset
        # c = f(xbar, ubar) - J [psi, v, a, d]bar
        vals = self._direct_vals
        vals[:, :h] = jac[5:8]
        vals[:, h:2 * h] = jac[8:]
        off = vals[:, 2 * h:]
        np.add(xbar[:3], inc[:3], out=off)
        off -= xbar[:3]
        t_v = jac[2:5] * xbar[3]
        t_ad = jac[5:].reshape(2, 3, h) * us_nom.T[:, None, :]
        t_v += t_ad[0]
        t_v += t_ad[1]
        off -= t_v
        off[:2] -= jac[:2] * xbar[2]
        self._direct_flat[:, self._direct_pos] = vals
        direct = self._direct
        # S, row by row: v (affine column: v0 + the offsets, (v + a dt) - v - a dt), psi (driven by v), x, y
        # (driven by psi and v); row 0 is x_0
        sens = self._sens
        sens[:, 0, n] = x_rel
        v_aff = sens[3, :, n]
        v_aff[1:] = xbar[3] + inc[3]
        v_aff[1:] -= xbar[3]
        v_aff[1:] -= inc[3]
        np.add.accumulate(v_aff, out=v_aff)
        s_psi = sens[2]
        np.multiply(jac[4][:, None], sens[3, :h], out=s_psi[1:])
        s_psi[1:] += direct[2]
        np.add.accumulate(s_psi, axis=0, out=s_psi)
        s_xy = sens[:2]
        np.multiply(jac[:2, :, None], s_psi[:h], out=s_xy[:, 1:])
        s_xy[:, 1:] += jac[2:4, :, None] * sens[3, :h]
        s_xy[:, 1:] += direct[:2]
        np.add.accumulate(s_xy, axis=1, out=s_xy)
        # bounds: d_0 within the first steer-rate step of prev; 0 <= v_k <= max(max_speed, what braking reaches)
        bu, bl = self._bu, self._bl
        dd0 = self._rate_bound
        hi_s, lo_s = self._box
        bu[h], bl[h] = min(hi_s, prev + dd0), max(lo_s, prev - dd0)
        v_free = v_aff[1:]
        np.negative(v_free, out=bl[self._r_v:])
        np.maximum(self._v_max0, x_rel[3] - self._v_brake, out=bu[self._r_v:])
        bu[self._r_v:] -= v_free
        # cost: the affine column becomes the error of the free response (added back for the states)
        pr = ref[1:]
        aff = sens[:, 1:, n]
        aff -= pr.T
        cs = self._cs
        np.cos(pr[:, 2], out=cs[0])
        np.sin(pr[:, 2], out=cs[1])
        kc, ks = self._sq_pos * cs[0], self._sq_pos * cs[1]  # (2, H): [w_lon c, w_lat c], [w_lon s, w_lat s]
        E = self._E
        t_x, t_y = sens[0, 1:], sens[1, 1:]
        np.multiply(kc[:, :, None], sens[:2, 1:], out=E[:2])  # w_lon c x, w_lat c y
        E[0] += ks[0][:, None] * t_y  # along: c x + s y
        E[1] -= ks[1][:, None] * t_x  # across: c y - s x
        np.multiply(self._sq_psi_v, sens[2:, 1:], out=E[2:])
        E2 = self._E2
        hess_aug = np.matmul(E2.T, E2, out=self._hess_aug)
        np.add(hess_aug[:n, :n], self._h_const, out=self._hess)
        grad = self._grad
        np.multiply(self._q_u_col, u_ref.T, out=grad.reshape(NU, h))
        grad += hess_aug[:n, n]
        grad[h] -= 2.0 * self._w_rate * prev
        aff += pr.T
        if not math.isfinite(float(np.add.reduce(hess_aug, axis=None))):
            return self._fallback(x0, prev, "non-finite condensed QP", t_start)
        got = self._daqp_solve(x0, prev, t_start)
        if isinstance(got, MPCSolution):
            return got
        u, iters = got
        u_aug = self._u_aug
        u_aug[:n] = u
        states = np.matmul(sens, u_aug).T.copy()  # the prediction of the linearised dynamics, (H+1, 4)
        inputs = u.reshape(NU, h).T.copy()
        return self._accept(x0, states, inputs, prev, origin, "solved", iters, t_start)

    def _fallback(self, x0: FloatArray, prev: float, why: str, t_start: float, iters: int = 0) -> MPCSolution:
        """Safe inputs when OSQP cannot be trusted: the rest of the previous plan if any, else braking.

        The previous plan is consumed one period per consecutive fallback and used for at most half the
        horizon (its tail is the least reliable); after that, or without a plan, the car brakes
        comfortably while holding its steering (it keeps following the curve it is on).
        """
        prm, cfg, h = self.params, self.config, self._h
        dd0 = self._first_rate_bound()
        finite_state = bool(np.all(np.isfinite(x0)))
        self._fallback_age += 1
        shifted = None
        if self._prev is not None and finite_state and self._fallback_age * cfg.period <= 0.5 * h * cfg.dt:
            shifted = self._shifted_previous(float(x0[2]))
        if shifted is not None:
            inputs = shifted[1].copy()
            kind = "fallback_shifted"
            self._prev = (shifted[0], inputs.copy())
        else:
            self._prev = None
            inputs = np.empty((h, NU))
            inputs[:, 0] = -prm.max_decel
            inputs[:, 1] = prev
            kind = "fallback_brake"
        inputs[0, 1] = min(max(inputs[0, 1], prev - dd0), prev + dd0)
        np.clip(inputs[:, 1], -prm.max_steer, prm.max_steer, out=inputs[:, 1])
        np.clip(inputs[:, 0], -prm.max_decel, prm.max_accel, out=inputs[:, 0])
        if finite_state:
            states = np.empty((h + 1, NX))
            states[0] = x0
            for k in range(h):
                states[k + 1] = step(states[k], inputs[k, 0], inputs[k, 1], cfg.dt, prm)
        else:
            states = np.full((h + 1, NX), np.nan)
        return MPCSolution(
            accel=float(inputs[0, 0]), steer=float(inputs[0, 1]), inputs=inputs, states=states,
            status=f"{kind}: {why}", solve_ms=(time.perf_counter() - t_start) * 1e3, iterations=iters,
            dt=cfg.dt,
        )


_DAQP_FLAGS = {
    2: "soft optimal", 1: "optimal", -1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
    -5: "non-convex", -6: "overdetermined initial active set",
}


def _daqp_flag(flag: int) -> str:
    """What a DAQP exit flag means (its documentation's table)."""
    return _DAQP_FLAGS.get(flag, "unknown")


def warm_up(config: MPCConfig | None = None) -> float:
    """Solve one small tracking problem now; returns its wall time [s]. A process's first DAQP solve loads the
    compiled kernels (0.2-0.8 s from numba's on-disk cache, 4-7 s compiling after an install or an edit): a caller
    whose first real solve must be fast (the decision server's first reply) pays it here, at start."""
    tracker = MPCTracker(VehicleParams(), config or MPCConfig())
    h = tracker.config.horizon
    ref = np.zeros((h + 1, 4))
    ref[:, 0] = 0.05 * np.arange(h + 1)
    ref[:, 3] = 0.5
    t0 = time.perf_counter()
    sol = tracker.solve([0.0, 0.0, 0.0, 0.5], ref, 0.0)
    took = time.perf_counter() - t0
    if not sol.ok:  # a solver that cannot solve a straight lane fails at start, not at the first frame
        raise RuntimeError(f"MPC warm-up: the {tracker.config.solver} solve of a straight lane failed ({sol.status})")
    return took


# ---------------------------------------------------------------------- references


def reference_from_path(
    path: FrenetFrame | ArrayLike,
    s0: float,
    speed: float | ArrayLike,
    dt: float,
    horizon: int,
) -> FloatArray:
    """Lane-keeping reference ``(H+1, 4)`` ``[x, y, psi, v]`` from a lane centre and a speed profile.

    ``path`` is the lane centre as a :class:`~tprl_sumo.sim.frenet.FrenetFrame` (or raw ``(n, 2)`` points
    [m], turned into an open one); ``s0`` [m] is where the reference starts on it (typically the ego's
    projection, :meth:`FrenetFrame.project`); ``speed`` [m/s] is a constant or ``H+1`` values at the knots
    (e.g. a car-following profile); positions advance by the trapezoidal integral of the speeds. Poses come
    from :meth:`FrenetFrame.poses` (headings interpolated between segments, so the heading term does not
    chatter at vertices); an open path continues straight beyond its ends so the horizon keeps advancing,
    a loop wraps. Headings are unwrapped along the horizon. Pass a frame built once per lane: building one
    from raw points costs O(n) per call.
    """
    frame = path if isinstance(path, FrenetFrame) else FrenetFrame(np.asarray(path, dtype=float))
    v = np.broadcast_to(np.asarray(speed, dtype=float), (horizon + 1,)).copy()
    v = np.maximum(v, 0.0)
    s = np.empty(horizon + 1)
    s[0] = s0
    s[1:] = s0 + np.cumsum(0.5 * dt * (v[:-1] + v[1:]))
    out = np.empty((horizon + 1, 4))
    out[:, :3] = frame.poses(s, extend=True)
    dpsi = np.diff(out[:, 2])  # unwrap (np.unwrap costs more than the sampling)
    out[1:, 2] = out[0, 2] + np.cumsum(dpsi - _TWO_PI * np.round(dpsi / _TWO_PI))
    out[:, 3] = v
    return out


def reference_from_trajectory(
    t: ArrayLike,
    traj: ArrayLike,
    t0: float,
    dt: float,
    horizon: int,
) -> FloatArray:
    """Reference ``(H+1, 4)`` at times ``t0 + k dt`` from a time-stamped trajectory (e.g. the planner's).

    ``t`` ``(n,)`` [s] increasing, ``traj`` ``(n, 4)`` ``[x, y, psi, v]``. Linear interpolation (heading along
    the shorter way between samples); before ``t[0]`` the first sample is held; after ``t[-1]`` the last
    sample is extrapolated straight along its heading at its speed (it holds still if that speed is 0).
    """
    tt = np.asarray(t, dtype=float)
    tr = np.asarray(traj, dtype=float)
    if tt.ndim != 1 or tr.shape != (len(tt), 4) or len(tt) < 1:
        raise ValueError(f"need t (n,) and traj (n, 4) with n >= 1, got {tt.shape!r} and {tr.shape!r}")
    tk = t0 + dt * np.arange(horizon + 1)
    out = np.empty((horizon + 1, 4))
    if len(tt) == 1:
        i0 = np.zeros(horizon + 1, dtype=np.int64)
        i1, w = i0, np.zeros(horizon + 1)
    else:
        i0 = np.clip(np.searchsorted(tt, tk, side="right") - 1, 0, len(tt) - 2)
        i1 = i0 + 1
        span = np.maximum(tt[i1] - tt[i0], 1e-12)
        w = np.clip((tk - tt[i0]) / span, 0.0, 1.0)
    a, b = tr[i0], tr[i1]
    out[:, 0] = a[:, 0] + w * (b[:, 0] - a[:, 0])
    out[:, 1] = a[:, 1] + w * (b[:, 1] - a[:, 1])
    out[:, 2] = a[:, 2] + w * wrap_angle(b[:, 2] - a[:, 2])
    out[:, 3] = a[:, 3] + w * (b[:, 3] - a[:, 3])
    late = tk > tt[-1]
    if np.any(late):
        last = tr[-1]
        extra = (tk[late] - tt[-1]) * max(last[3], 0.0)
        out[late, 0] = last[0] + extra * math.cos(last[2])
        out[late, 1] = last[1] + extra * math.sin(last[2])
        out[late, 2] = last[2]
        out[late, 3] = last[3]
    out[:, 2] = np.unwrap(out[:, 2])
    return out
