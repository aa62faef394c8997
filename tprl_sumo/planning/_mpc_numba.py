"""numba kernels of the condensed MPC QP (``MPCConfig.solver == "daqp"``): one solve's arithmetic around DAQP.

Imported only by :meth:`tprl_sumo.planning.mpc.MPCTracker._build_condensed` (numba costs ~100 MB of RSS and a
compile on first use; the OSQP default never imports it). Compiled with ``cache=True`` (machine code kept in
``__pycache__`` beside this file, or numba's user-wide cache when that is not writable, or nowhere: see
:func:`_jit`) and without fastmath, so
every result is the IEEE result of the loops as written.

The mathematics is that of ``MPCTracker._solve_condensed_numpy`` (the numpy version, kept as the reference):
the same nominal (the shifted previous solution, else the reference), the same discrete Jacobian of the bicycle,
the same sensitivity recursion, cost and bounds, each entry by the same floating-point operations in the same
order -- except the sums of ``E'E`` and ``S [u; 1]``, which numpy leaves to BLAS (blocked, its own order) and
these loops add row by row, and the transcendental functions (numba calls libm; numpy may use its own SIMD
versions). So the two agree to the last bits, not bit for bit.

Layout of ``prm`` (float64): see :data:`PRM_FIELDS`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

__all__ = ["PRM_FIELDS", "condensed_qp", "condensed_solution"]

#: the constants the kernels take, in the order of the ``prm`` array
PRM_FIELDS = (
    "dt", "wheelbase", "half_dt2", "u_lo_a", "u_lo_d", "u_hi_a", "u_hi_d", "dev_p", "dev_psi", "two_w_rate",
    "q_a", "q_d", "rate_bound", "hi_s", "lo_s", "v_max", "shift", "max_decel", "hold",
)
(_DT, _WB, _HALF_DT2, _ULO_A, _ULO_D, _UHI_A, _UHI_D, _DEV_P, _DEV_PSI, _TWO_W_RATE, _Q_A, _Q_D, _RATE_BOUND,
 _HI_S, _LO_S, _V_MAX, _SHIFT, _MAX_DECEL, _HOLD) = range(len(PRM_FIELDS))

_TWO_PI = 2.0 * math.pi


def _jit(func: Callable[..., Any]) -> Any:
    """``numba.njit(cache=True)``, or without the on-disk cache when numba finds no writable place for it (neither
    ``__pycache__`` beside this file nor its user-wide cache directory: numba then raises at decoration); the
    kernels are then compiled in every process that uses them (seconds)."""
    try:
        return numba.njit(cache=True)(func)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return numba.njit(func)


@_jit
def _nominal(x_rel, ref, has_prev, prev_states, prev_inputs, origin, prm, u_ref, xs, us):
    """Unwrap ``ref``'s headings in place, the feed-forward ``u_ref`` and the nominal ``xs`` (H+1, 4), ``us``
    (H, 2) (``_nominal`` of the numpy path). Returns True when the nominal is the shifted previous solution."""
    h = u_ref.shape[0]
    # _unwrap_near: first value on the branch nearest psi0, then steps wrapped to (-pi, pi], running sum
    psi0 = x_rel[2]
    prev_raw = ref[0, 2]
    acc = prev_raw + _TWO_PI * np.rint((psi0 - prev_raw) / _TWO_PI)
    ref[0, 2] = acc
    for k in range(1, h + 1):
        raw = ref[k, 2]
        st = raw - prev_raw
        acc = acc + (st - _TWO_PI * np.rint(st / _TWO_PI))
        prev_raw = raw
        ref[k, 2] = acc
    # _reference_inputs
    dt, wb = prm[_DT], prm[_WB]
    for k in range(h):
        d0 = ref[k + 1, 0] - ref[k, 0]
        d1 = ref[k + 1, 1] - ref[k, 1]
        d2 = ref[k + 1, 2] - ref[k, 2]
        d3 = ref[k + 1, 3] - ref[k, 3]
        ds = math.hypot(d0, d1)
        kap = d2 / max(ds, 1e-6) if ds > 1e-6 else 0.0
        a = d3 / dt
        d = math.atan(wb * kap)
        u_ref[k, 0] = min(max(a, prm[_ULO_A]), prm[_UHI_A])
        u_ref[k, 1] = min(max(d, prm[_ULO_D]), prm[_UHI_D])
    if has_prev:
        # _shifted_previous, then relative to origin, then the gap test
        shift = prm[_SHIFT]
        if shift == 1.0:
            for k in range(h):
                for i in range(4):
                    xs[k, i] = prev_states[k + 1, i]
            for i in range(4):
                xs[h, i] = 2.0 * prev_states[h, i] - prev_states[h - 1, i]
            for k in range(h - 1):
                us[k, 0] = prev_inputs[k + 1, 0]
                us[k, 1] = prev_inputs[k + 1, 1]
            us[h - 1, 0] = prev_inputs[h - 1, 0]
            us[h - 1, 1] = prev_inputs[h - 1, 1]
        else:
            for k in range(h + 1):
                t = k + shift
                i0 = min(int(math.floor(t)), h)
                frac = t - i0
                i1 = min(i0 + 1, h + 1)
                for i in range(4):
                    e0 = prev_states[i0, i] if i0 <= h else 2.0 * prev_states[h, i] - prev_states[h - 1, i]
                    e1 = prev_states[i1, i] if i1 <= h else 2.0 * prev_states[h, i] - prev_states[h - 1, i]
                    xs[k, i] = (1.0 - frac) * e0 + frac * e1
                if k < h:
                    j = min(i0, h - 1)  # ext_u[h] = inputs[h - 1]
                    us[k, 0] = prev_inputs[j, 0]
                    us[k, 1] = prev_inputs[j, 1]
        turns = np.rint((psi0 - xs[0, 2]) / _TWO_PI)
        if turns != 0.0:
            for k in range(h + 1):
                xs[k, 2] += _TWO_PI * turns
        for k in range(h + 1):
            xs[k, 0] -= origin[0]
            xs[k, 1] -= origin[1]
        g0, g1, g2 = xs[0, 0] - x_rel[0], xs[0, 1] - x_rel[1], xs[0, 2] - x_rel[2]
        if not (math.hypot(g0, g1) > prm[_DEV_P] or abs(g2) > prm[_DEV_PSI]):
            return True
    for k in range(h + 1):
        for i in range(4):
            xs[k, i] = ref[k, i]
    for k in range(h):
        us[k, 0] = u_ref[k, 0]
        us[k, 1] = u_ref[k, 1]
    return False


@_jit
def _jacobian(xs, us, prm, jac, inc):
    """``MPCTracker._jacobian`` for the first H rows of ``xs``: ``jac`` (11, H), ``inc`` (4, H)."""
    h = us.shape[0]
    dt, wb, half_dt2 = prm[_DT], prm[_WB], prm[_HALF_DT2]
    # th first: the series for g is used only when |th| < 0.2 at every stage (as the numpy path)
    series = True
    for k in range(h):
        s = xs[k, 3] * dt + 0.5 * us[k, 0] * dt * dt
        kap = math.tan(us[k, 1]) / wb
        th = 0.5 * kap * s
        if not abs(th) < 0.2:
            series = False
    for k in range(h):
        psi, v, a, d = xs[k, 2], xs[k, 3], us[k, 0], us[k, 1]
        s = v * dt + 0.5 * a * dt * dt
        tan_d = math.tan(d)
        kap = tan_d / wb
        th = 0.5 * kap * s
        th2 = th * th
        if series:
            g = 1.0 - th2 * (1.0 / 6.0 - th2 / 120.0)
            dg = th * (th2 / 30.0 - 1.0 / 3.0)
        elif abs(th) < 1e-4:
            g = 1.0 - th2 / 6.0
            dg = -th / 3.0
        else:
            g = math.sin(th) / th
            dg = (math.cos(th) - g) / th
        mid = psi + th
        c = math.cos(mid)
        sn = math.sin(mid)
        gc, gs = g * c, g * sn
        dth_x = s * (dg * c + gs * -1.0)
        dth_y = s * (dg * sn + gc * 1.0)
        w0 = gc + dth_x * 0.5 * kap
        w1 = gs + dth_y * 0.5 * kap
        dk_th = 0.5 * s * (1.0 + tan_d * tan_d) / wb
        sg = s * g
        inc0, inc1 = sg * c, sg * sn
        inc[0, k], inc[1, k] = inc0, inc1
        inc[2, k] = th * 2.0
        inc[3, k] = a * dt
        jac[0, k] = inc1 * -1.0
        jac[1, k] = inc0 * 1.0
        jac[2, k], jac[3, k], jac[4, k] = w0 * dt, w1 * dt, kap * dt
        jac[5, k], jac[6, k], jac[7, k] = w0 * half_dt2, w1 * half_dt2, kap * half_dt2
        jac[8, k], jac[9, k], jac[10, k] = dth_x * dk_th, dth_y * dk_th, 2.0 * dk_th


@_jit
def condensed_qp(x_rel, ref, prev, has_prev, prev_states, prev_inputs, origin, prm, arr, sens, hess_aug, hess,
                 grad, bu, bl, E, work):
    """One solve's condensed QP into the preallocated arrays: ``sens`` (4, H+1, 2H+1) the state sensitivities
    (last column the free response), ``hess`` (2H, 2H), ``grad`` (2H,), the bounds ``bu``, ``bl`` (their varying
    entries). ``arr`` packs the constant arrays: rows 0-1 ``sq_pos`` (2, H), rows 2-3 ``sq_psi_v``, row 4
    ``v_brake`` (the first H columns of each), rows 5.. the input cost (2H, 2H); ``work`` is scratch
    (max(H+1, 15), H+8). ``ref`` (relative to ``origin``) has its headings unwrapped in place. Returns 0, or 1
    when the Hessian is not finite (the caller falls back)."""
    h = ref.shape[0] - 1
    n = 2 * h
    u_ref = work[:h, 0:2]
    xs = work[:, 2:6]
    us = work[:h, 6:8]
    jac = work[:11, 8:8 + h]
    inc = work[11:15, 8:8 + h]
    _nominal(x_rel, ref, has_prev, prev_states, prev_inputs, origin, prm, u_ref, xs, us)
    _jacobian(xs, us, prm, jac, inc)
    # the sensitivities: row 0 is x_0; v (its input part constant, set up once), psi, x, y by their recursions
    for i in range(4):
        sens[i, 0, n] = x_rel[i]
    v_acc = x_rel[3]
    for k in range(h):
        v_acc = v_acc + (((xs[k, 3] + inc[3, k]) - xs[k, 3]) - inc[3, k])
        sens[3, k + 1, n] = v_acc
    for k in range(h):
        # direct terms of stage k: d/d a_k, d/d d_k, the affine offset c = f(xbar, ubar) - J [psi, v, a, d]bar
        t2 = (jac[4, k] * xs[k, 3] + jac[7, k] * us[k, 0]) + jac[10, k] * us[k, 1]
        off2 = ((xs[k, 2] + inc[2, k]) - xs[k, 2]) - t2
        j4 = jac[4, k]
        for j in range(n + 1):
            sens[2, k + 1, j] = sens[2, k, j] + (j4 * sens[3, k, j] + 0.0)
        sens[2, k + 1, k] = sens[2, k, k] + (j4 * sens[3, k, k] + jac[7, k])
        sens[2, k + 1, h + k] = sens[2, k, h + k] + (j4 * sens[3, k, h + k] + jac[10, k])
        sens[2, k + 1, n] = sens[2, k, n] + (j4 * sens[3, k, n] + off2)
        for i in range(2):
            t = (jac[2 + i, k] * xs[k, 3] + jac[5 + i, k] * us[k, 0]) + jac[8 + i, k] * us[k, 1]
            off = (((xs[k, i] + inc[i, k]) - xs[k, i]) - t) - jac[i, k] * xs[k, 2]
            jp, jv = jac[i, k], jac[2 + i, k]
            for j in range(n + 1):
                sens[i, k + 1, j] = sens[i, k, j] + ((jp * sens[2, k, j] + jv * sens[3, k, j]) + 0.0)
            sens[i, k + 1, k] = sens[i, k, k] + ((jp * sens[2, k, k] + jv * sens[3, k, k]) + jac[5 + i, k])
            sens[i, k + 1, h + k] = sens[i, k, h + k] + ((jp * sens[2, k, h + k] + jv * sens[3, k, h + k])
                                                         + jac[8 + i, k])
            sens[i, k + 1, n] = sens[i, k, n] + ((jp * sens[2, k, n] + jv * sens[3, k, n]) + off)
    # bounds: d_0 within the first steer-rate step of prev; 0 <= v_k <= max(max_speed, what braking reaches)
    dd0 = prm[_RATE_BOUND]
    bu[h] = min(prm[_HI_S], prev + dd0)
    bl[h] = max(prm[_LO_S], prev - dd0)
    r_v = n + h - 1
    for k in range(h):
        v_free = sens[3, k + 1, n]
        bl[r_v + k] = -v_free
        bu[r_v + k] = max(prm[_V_MAX], x_rel[3] - arr[4, k]) - v_free
    # cost rows E (4H, 2H+1): errors along / across the reference, heading, speed, of x_k = S_k [u; 1] - ref_k
    for k in range(h):
        for i in range(4):
            sens[i, k + 1, n] -= ref[k + 1, i]
        c = math.cos(ref[k + 1, 2])
        s = math.sin(ref[k + 1, 2])
        kc0, kc1 = arr[0, k] * c, arr[1, k] * c
        ks0, ks1 = arr[0, k] * s, arr[1, k] * s
        for j in range(n + 1):
            x, y = sens[0, k + 1, j], sens[1, k + 1, j]
            E[k, j] = kc0 * x + ks0 * y
            E[h + k, j] = kc1 * y - ks1 * x
            E[2 * h + k, j] = arr[2, k] * sens[2, k + 1, j]
            E[3 * h + k, j] = arr[3, k] * sens[3, k + 1, j]
        for i in range(4):
            sens[i, k + 1, n] += ref[k + 1, i]
    # E'E, upper triangle, row by row of E over its non-zeros: stage k's row depends on a_0..a_k, d_0..d_k and the
    # affine column (the other entries are exact zeros, which add nothing); then mirrored
    hess_aug[:, :] = 0.0
    for r in range(4 * h):
        k = r % h
        e = E[r]
        for ia in range(2 * k + 3):
            i = ia if ia <= k else (h + ia - k - 1 if ia <= 2 * k + 1 else n)
            ei = e[i]
            row = hess_aug[i]
            if i < h:
                for j in range(i, k + 1):
                    row[j] += ei * e[j]
                for j in range(h, h + k + 1):
                    row[j] += ei * e[j]
            elif i < n:
                for j in range(i, h + k + 1):
                    row[j] += ei * e[j]
            row[n] += ei * e[n]
    total = 0.0
    for i in range(n + 1):
        for j in range(i + 1, n + 1):
            hess_aug[j, i] = hess_aug[i, j]
    for i in range(n + 1):
        for j in range(n + 1):
            total += hess_aug[i, j]
    if not math.isfinite(total):
        return 1
    for i in range(n):
        for j in range(n):
            hess[i, j] = hess_aug[i, j] + arr[5 + i, j]
    for k in range(h):
        grad[k] = prm[_Q_A] * u_ref[k, 0] + hess_aug[k, n]
        grad[h + k] = prm[_Q_D] * u_ref[k, 1] + hess_aug[h + k, n]
    grad[h] -= prm[_TWO_W_RATE] * prev
    return 0


@_jit
def condensed_solution(sens, u, x0, origin, prev, prm, states, inputs):
    """From DAQP's ``u``: the predicted states ``S [u; 1]`` (world coordinates, ``states[0] = x0``, v >= 0) and
    the inputs (H, 2) clipped as ``MPCTracker._accept`` clips them."""
    h = inputs.shape[0]
    n = 2 * h
    for k in range(h + 1):
        for i in range(4):
            acc = 0.0
            for j in range(n):
                acc += sens[i, k, j] * u[j]
            states[k, i] = acc + sens[i, k, n]
    for k in range(h):
        inputs[k, 0] = min(max(u[k], prm[_ULO_A]), prm[_UHI_A])
        inputs[k, 1] = min(max(u[h + k], prm[_ULO_D]), prm[_UHI_D])
    dd0 = prm[_RATE_BOUND]
    inputs[0, 1] = min(max(inputs[0, 1], prev - dd0), prev + dd0)
    inputs[0, 0] = min(inputs[0, 0], max(-prm[_MAX_DECEL], (prm[_V_MAX] - x0[3]) / prm[_HOLD]))
    for k in range(h + 1):
        states[k, 0] += origin[0]
        states[k, 1] += origin[1]
    for i in range(4):
        states[0, i] = x0[i]
    for k in range(h + 1):
        states[k, 3] = max(states[k, 3], 0.0)
