"""Road corridor and obstacle predictions for the lane-change planner.

`Corridor` wraps a route's Frenet frame (reference = centre line of lane 0, d positive to the left) with what
the planner needs many times per plan, precomputed once per route:

- a uniformly resampled copy of the reference line, so that projecting a batch of points near known arc
  lengths costs a fixed, small window of segments per point (`project_near`) — robust where a route crosses
  itself (the crossroad lap passes the centre junction more than once), unlike a global Cartesian grid;
- a Gaussian-smoothed copy with heading and curvature, for generating smooth paths in Frenet coordinates
  (SUMO lane shapes have kinks and centimetre wiggles at junction internal lanes that would otherwise show up
  as curvature spikes);
- the drivable lateral range ``[-lane_width / 2, (n_lanes - 1/2) * lane_width]``.

`ObstaclePrediction` is the predicted motion of one other vehicle (centre pose over absolute time);
`predict_along_frame` builds one for constant speed along the frame at a fixed lateral offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

from tprl_sumo.sim.frenet import FrenetFrame

__all__ = ["Corridor", "ObstaclePrediction", "predict_along_frame"]

FloatArray = NDArray[np.float64]


@dataclass
class Corridor:
    """The drivable road along one route, with precomputed lookups (build once per route, reuse per plan).

    Args:
        frame: the route's Frenet frame (reference line = lane 0's centre line).
        lane_width: lane width [m].
        n_lanes: number of parallel lanes, lane 0 rightmost.
        resolution: resampling step of the reference line [m]; 0.1 m keeps the chord error below 1 mm on the
            tightest junction turn (radius ~1 m).
        smooth_sigma: standard deviation of the Gaussian smoothing of the path-generation reference [m]
            (shrinks a radius-R arc by about sigma^2 / (2 R): 9 mm at R = 1.2 m with the default).
    """

    frame: FrenetFrame
    lane_width: float = 0.5
    n_lanes: int = 2
    resolution: float = 0.1
    smooth_sigma: float = 0.15
    #: the net's size against the model-car nets' (lane width / 0.5 m): resolution, smoothing and the projection
    #: windows are model-car values multiplied by it (`for_lanes`), as the net's curves grow with its lanes
    net_scale: float = 1.0
    # ---- precomputed (filled in __post_init__)
    closed: bool = field(init=False)
    length: float = field(init=False)
    ds: float = field(init=False)

    def __post_init__(self) -> None:
        if self.lane_width <= 0 or self.n_lanes < 1:
            raise ValueError(f"Corridor needs lane_width > 0 and n_lanes >= 1, got {self.lane_width!r}, "
                             f"{self.n_lanes!r}")
        f = self.frame
        self.closed = bool(f.closed)
        self.length = float(f.length)
        n = max(int(math.ceil(self.length / (self.resolution * self.net_scale))), 2)
        self.ds = self.length / n
        s_nodes = np.arange(n + 1) * self.ds
        pts = np.asarray(f.xy(np.minimum(s_nodes, self.length - 1e-9) if self.closed else s_nodes, 0.0))
        if self.closed:
            pts = pts[:-1]  # n unique points; segment i joins point i and (i + 1) % n
            a, b = pts, np.roll(pts, -1, axis=0)
        else:
            a, b = pts[:-1], pts[1:]
        seg = b - a
        seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-12)
        self._a = a
        self._u = seg / seg_len[:, None]
        self._seg_len = seg_len
        self._n_seg = len(a)
        # 1-D copies: `take` on 1-D arrays is ~10x faster than gathering rows of an (n, 2) array
        self._ax, self._ay = a[:, 0].copy(), a[:, 1].copy()
        self._ux, self._uy = self._u[:, 0].copy(), self._u[:, 1].copy()
        self._inv_len = 1.0 / seg_len
        # the same per segment in one (5, n) array: one `take` gathers a point window's ux, uy, ax, ay, length
        self._seg_rows = np.ascontiguousarray(np.stack([self._ux, self._uy, self._ax, self._ay, seg_len]))
        # ---- smoothed reference for path generation
        sigma = max(self.smooth_sigma * self.net_scale / self.ds, 1e-6)
        mode = "wrap" if self.closed else "nearest"
        sm = np.stack([gaussian_filter1d(pts[:, i], sigma, mode=mode) for i in range(2)], axis=1)
        if self.closed:
            nxt, prv = np.roll(sm, -1, axis=0), np.roll(sm, 1, axis=0)
            tan = nxt - prv
        else:
            tan = np.gradient(sm, axis=0)
        theta = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
        if self.closed:
            # heading and curvature at the n unique nodes, periodic
            dl = np.linalg.norm(np.roll(sm, -1, axis=0) - sm, axis=1)
            dth = np.angle(np.exp(1j * (np.roll(theta, -1) - theta)))
            kap_seg = dth / np.maximum(dl, 1e-12)
            kappa = 0.5 * (kap_seg + np.roll(kap_seg, 1))
            self._sm_xy = np.vstack([sm, sm[:1]])
            turn = float(np.sum(dth))
            self._sm_theta = np.concatenate([theta, [theta[0] + turn]])
            self._sm_kappa = np.concatenate([kappa, kappa[:1]])
        else:
            dl = np.linalg.norm(np.diff(sm, axis=0), axis=1)
            dth = np.diff(theta)
            kap_seg = dth / np.maximum(dl, 1e-12)
            kappa = np.concatenate([[kap_seg[0]], 0.5 * (kap_seg[1:] + kap_seg[:-1]), [kap_seg[-1]]])
            self._sm_xy = sm
            self._sm_theta = theta
            self._sm_kappa = kappa
        self._sm_s = np.arange(len(self._sm_xy)) * self.ds
        self._sm_x = self._sm_xy[:, 0].copy()
        self._sm_y = self._sm_xy[:, 1].copy()
        self._x_list = self._sm_x.tolist()
        self._y_list = self._sm_y.tolist()
        self._theta_list = self._sm_theta.tolist()
        self._kappa_list = self._sm_kappa.tolist()

    # ------------------------------------------------------------------------------------------ factories
    @classmethod
    def from_route(cls, geometry, **kwargs) -> Corridor:
        """Corridor of a `tprl_sumo.sim.route.RouteGeometry` (its frame, lane width and lane count)."""
        return cls(frame=geometry.frame, lane_width=float(geometry.lane_width), n_lanes=int(geometry.n_lanes),
                   **kwargs)

    # ------------------------------------------------------------------------------------------ lanes
    def lane_centre_d(self, k: int) -> float:
        """Lateral offset of lane k's centre [m]."""
        return k * self.lane_width

    @property
    def d_min(self) -> float:
        """Right road boundary [m]."""
        return -0.5 * self.lane_width

    @property
    def d_max(self) -> float:
        """Left road boundary [m]."""
        return (self.n_lanes - 0.5) * self.lane_width

    def lane_index(self, d: np.ndarray | float) -> np.ndarray | int:
        """Lane containing lateral offset d (clipped to the road's lanes)."""
        k = np.clip(np.floor(np.asarray(d, dtype=float) / self.lane_width + 0.5), 0, self.n_lanes - 1)
        return int(k) if np.ndim(k) == 0 else k.astype(int)

    def wrap(self, s: np.ndarray | float) -> np.ndarray | float:
        """s into [0, length) on a loop (unchanged on an open route) [m]."""
        return np.mod(s, self.length) if self.closed else s

    def gap(self, s_from: np.ndarray | float, s_to: np.ndarray | float) -> np.ndarray:
        """Signed longitudinal distance s_to - s_from [m]; on a loop the shortest one."""
        ds = np.asarray(s_to, dtype=float) - np.asarray(s_from, dtype=float)
        if self.closed:
            ds = np.mod(ds + 0.5 * self.length, self.length) - 0.5 * self.length
        return ds

    def inside(self, s: np.ndarray, d: np.ndarray, radius: float, margin: float = 0.0) -> np.ndarray:
        """Circles of `radius` [m] at (s, d) lie inside the drivable road with `margin` [m] to spare."""
        ok = (d - radius >= self.d_min + margin) & (d + radius <= self.d_max - margin)
        if not self.closed:
            ok &= (s >= 0.0) & (s <= self.length)
        return ok

    # ------------------------------------------------------------------------------------------ projection
    def project_near(
        self, x: np.ndarray, y: np.ndarray, s_hint: np.ndarray | float, back: float | None = None,
        ahead: float | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """(s, d) [m] of points whose arc length is known to lie in [s_hint - back, s_hint + ahead] (default
        0.35 m x `net_scale` each).

        Vectorised over any shape; `s_hint` broadcasts against `x`. Each point is tested against the fixed
        window of resampled segments around its hint only, so the cost is O(points x window) and a route that
        crosses itself is never confused with its other branch.
        """
        x = np.asarray(x, dtype=float)
        shape = x.shape
        px = x.ravel()
        py = np.asarray(y, dtype=float).ravel()
        h = np.asarray(s_hint, dtype=float)
        h = h.ravel() if h.shape == shape else np.broadcast_to(h, shape).ravel()
        back = 0.35 * self.net_scale if back is None else back
        ahead = 0.35 * self.net_scale if ahead is None else ahead
        nb = int(math.ceil(back / self.ds)) + 1
        nw = nb + int(math.ceil(ahead / self.ds)) + 2
        first = np.floor(h * (1.0 / self.ds)).astype(np.int64) - nb
        idx = first[:, None] + np.arange(nw)
        if len(first) and (first.min() < 0 or first.max() > self._n_seg - nw):  # some window leaves [0, n_seg)
            if self.closed:
                idx %= self._n_seg
            else:
                np.maximum(idx, 0, out=idx)
                np.minimum(idx, self._n_seg - 1, out=idx)
        g = self._seg_rows.take(idx, axis=1)  # (5, points, window)
        ux, uy = g[0], g[1]
        rx = px[:, None] - g[2]
        ry = py[:, None] - g[3]
        t = rx * ux + ry * uy
        np.maximum(t, 0.0, out=t)
        np.minimum(t, g[4], out=t)
        ex = rx - t * ux
        ey = ry - t * uy
        flat = np.argmin(ex * ex + ey * ey, axis=1) + np.arange(len(px)) * nw
        seg = idx.ravel().take(flat)
        s = (seg + t.ravel().take(flat) * self._inv_len.take(seg)) * self.ds
        d = ux.ravel().take(flat) * ry.ravel().take(flat) - uy.ravel().take(flat) * rx.ravel().take(flat)
        if self.closed and len(s) and s.max() >= self.length:  # np.mod leaves [0, length) unchanged
            s = np.mod(s, self.length)
        return s.reshape(shape), d.reshape(shape)

    def project(
        self, x: np.ndarray, y: np.ndarray, heading: np.ndarray | None = None, max_heading_err: float = 1.0
    ) -> tuple[FloatArray, FloatArray, np.ndarray]:
        """Global (s, d, aligned) [m, m, bool] of points, optionally only onto segments whose direction is within
        `max_heading_err` [rad] of the point's `heading` (disambiguates crossings); `aligned` is False where no
        segment qualifies (then s, d come from the nearest segment regardless of direction). Costs
        O(points x segments): use it once per obstacle, not in the search loop.
        """
        px = np.atleast_1d(np.asarray(x, dtype=float)).ravel()
        py = np.atleast_1d(np.asarray(y, dtype=float)).ravel()
        s_out = np.empty(len(px))
        d_out = np.empty(len(px))
        al_out = np.ones(len(px), dtype=bool)
        seg_head = np.arctan2(self._u[:, 1], self._u[:, 0])
        chunk = max(1, 200_000 // self._n_seg)
        for c0 in range(0, len(px), chunk):
            sl = slice(c0, c0 + chunk)
            rx = px[sl, None] - self._a[None, :, 0]
            ry = py[sl, None] - self._a[None, :, 1]
            t = np.clip(rx * self._u[:, 0] + ry * self._u[:, 1], 0.0, self._seg_len)
            ex = rx - t * self._u[:, 0]
            ey = ry - t * self._u[:, 1]
            dist2 = ex * ex + ey * ey
            if heading is not None:
                hd = np.atleast_1d(np.asarray(heading, dtype=float)).ravel()[sl]
                err = np.abs(np.angle(np.exp(1j * (hd[:, None] - seg_head[None, :]))))
                good = err <= max_heading_err
                any_good = good.any(axis=1)
                dist2 = np.where(good | ~any_good[:, None], dist2, np.inf)
                al_out[sl] = any_good
            j = np.argmin(dist2, axis=1)
            rows = np.arange(len(j))
            s_out[sl] = (j + t[rows, j] / self._seg_len[j]) * self.ds
            d_out[sl] = self._u[j, 0] * ry[rows, j] - self._u[j, 1] * rx[rows, j]
        if self.closed:
            s_out = np.mod(s_out, self.length)
        return s_out, d_out, al_out

    # ------------------------------------------------------------------------------------------ smooth reference
    def _interp_sm(self, s: np.ndarray) -> tuple[np.ndarray, FloatArray]:
        s = np.asarray(s, dtype=float)
        if self.closed:
            s = np.mod(s, self.length)
        else:
            s = np.minimum(np.maximum(s, 0.0), self.length)
        f = s * (1.0 / self.ds)
        i = np.minimum(f.astype(np.int64), len(self._sm_s) - 2)
        return i, f - i

    def ref_pose(self, s: np.ndarray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Smoothed reference point (..., 2) [m], heading [rad] and curvature [1/m] at arc length s."""
        i, w = self._interp_sm(s)
        x0, y0 = self._sm_x.take(i), self._sm_y.take(i)
        x = x0 + (self._sm_x.take(i + 1) - x0) * w
        y = y0 + (self._sm_y.take(i + 1) - y0) * w
        t0, k0 = self._sm_theta.take(i), self._sm_kappa.take(i)
        th = t0 + (self._sm_theta.take(i + 1) - t0) * w
        k = k0 + (self._sm_kappa.take(i + 1) - k0) * w
        return np.stack([x, y], axis=-1), th, k

    def ref_scalar(self, s: float) -> tuple[float, float]:
        """(heading [rad], curvature [1/m]) of the smoothed reference at one arc length s [m]; pure Python (fast
        for the search's per-node calls)."""
        s = s % self.length if self.closed else min(max(s, 0.0), self.length)
        f = s / self.ds
        i = min(int(f), len(self._theta_list) - 2)
        w = f - i
        th, kp = self._theta_list, self._kappa_list
        return th[i] + (th[i + 1] - th[i]) * w, kp[i] + (kp[i + 1] - kp[i]) * w

    def ref_point_scalar(self, s: float) -> tuple[float, float, float, float]:
        """(x [m], y [m], heading [rad], curvature [1/m]) of the smoothed reference at one arc length s [m]."""
        s = s % self.length if self.closed else min(max(s, 0.0), self.length)
        f = s / self.ds
        i = min(int(f), len(self._theta_list) - 2)
        w = f - i
        xs, ys, th, kp = self._x_list, self._y_list, self._theta_list, self._kappa_list
        return (xs[i] + (xs[i + 1] - xs[i]) * w, ys[i] + (ys[i + 1] - ys[i]) * w,
                th[i] + (th[i + 1] - th[i]) * w, kp[i] + (kp[i + 1] - kp[i]) * w)

    def ref_curvature(self, s: np.ndarray | float) -> np.ndarray | float:
        """Curvature of the smoothed reference line at s [1/m] (left turn > 0)."""
        i, w = self._interp_sm(np.asarray(s, dtype=float))
        k = self._sm_kappa.take(i) * (1.0 - w) + self._sm_kappa.take(i + 1) * w
        return float(k) if np.ndim(k) == 0 else k

    def ref_heading(self, s: np.ndarray | float) -> np.ndarray | float:
        """Heading of the smoothed reference line at s [rad]."""
        i, w = self._interp_sm(np.asarray(s, dtype=float))
        th = self._sm_theta.take(i) * (1.0 - w) + self._sm_theta.take(i + 1) * w
        return float(th) if np.ndim(th) == 0 else th

    def offset_xy(self, s: np.ndarray, d: np.ndarray) -> FloatArray:
        """Cartesian points at (s, d) on the smoothed reference [m], shape (..., 2)."""
        xy, th, _ = self.ref_pose(s)
        d = np.asarray(d, dtype=float)
        return np.stack([xy[..., 0] - np.sin(th) * d, xy[..., 1] + np.cos(th) * d], axis=-1)

    def boundary_xy(self, d: float, n: int | None = None) -> FloatArray:
        """Polyline (n, 2) [m] of the line at constant offset d along the whole route (for plotting)."""
        n = n or len(self._sm_s)
        s = np.linspace(0.0, self.length, n)
        return np.asarray(self.frame.xy(s, np.full(n, d)))


@dataclass
class ObstaclePrediction:
    """Predicted motion of one other vehicle.

    Attributes:
        times: (T,) absolute simulation times [s], increasing.
        xy: (T, 2) position of the vehicle's body CENTRE [m].
        psi: (T,) heading [rad, CCW from +x].
        length: body length [m].
        width: body width [m].
        vid: SUMO vehicle id.
        s, d: optional (T,) route coordinates of the centre [m] (s may run past the lap length); when given
            the planner skips projecting the prediction onto the route (``predict_along_frame`` fills them).
    """

    times: np.ndarray
    xy: np.ndarray
    psi: np.ndarray
    length: float
    width: float
    vid: str = ""
    s: np.ndarray | None = None
    d: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=float).ravel()
        self.xy = np.asarray(self.xy, dtype=float).reshape(-1, 2)
        self.psi = np.asarray(self.psi, dtype=float).ravel()
        if not (len(self.times) == len(self.xy) == len(self.psi)) or len(self.times) < 1:
            raise ValueError(f"ObstaclePrediction {self.vid!r}: times, xy, psi need the same length >= 1, got "
                             f"{len(self.times)}, {len(self.xy)}, {len(self.psi)}")
        if len(self.times) > 1 and np.any(np.diff(self.times) <= 0):
            raise ValueError(f"ObstaclePrediction {self.vid!r}: times must be strictly increasing")
        if self.s is not None:
            self.s = np.asarray(self.s, dtype=float).ravel()
            self.d = np.asarray(self.d, dtype=float).ravel()
            if len(self.s) != len(self.times) or len(self.d) != len(self.times):
                raise ValueError(f"ObstaclePrediction {self.vid!r}: s and d must match times in length")
        self._psi_un = np.unwrap(self.psi) if len(self.psi) > 1 else self.psi.copy()
        if len(self.times) > 1:
            self._vel_end = (self.xy[-1] - self.xy[-2]) / (self.times[-1] - self.times[-2])
        else:
            self._vel_end = np.zeros(2)

    def pose_at(self, t: np.ndarray | float) -> tuple[FloatArray, FloatArray]:
        """Centre (..., 2) [m] and heading [rad] at times t [s]: linear interpolation, constant-velocity
        extrapolation after the last sample, held before the first."""
        t = np.asarray(t, dtype=float)
        tt = self.times
        x = np.interp(t, tt, self.xy[:, 0])
        y = np.interp(t, tt, self.xy[:, 1])
        psi = np.interp(t, tt, self._psi_un)
        if len(tt) > 1:
            late = np.maximum(t - tt[-1], 0.0)
            x = x + self._vel_end[0] * late
            y = y + self._vel_end[1] * late
        return np.stack([x, y], axis=-1), psi


def predict_along_frame(
    frame: FrenetFrame,
    s0: float,
    d0: float,
    v: float,
    t0: float,
    horizon: float,
    dt: float,
    length: float,
    width: float,
    vid: str = "",
) -> ObstaclePrediction:
    """Constant speed `v` [m/s] along `frame` at fixed lateral offset `d0` [m], from centre arc length `s0` [m]
    at time `t0` [s] for `horizon` [s] sampled every `dt` [s]."""
    n = int(math.floor(horizon / dt + 1e-9)) + 1
    times = t0 + dt * np.arange(n)
    s = s0 + v * (times - t0)
    xy = np.asarray(frame.xy(s, np.full(n, d0)))
    psi = np.asarray(frame.heading(s), dtype=float)
    return ObstaclePrediction(times=times, xy=xy, psi=np.unwrap(np.atleast_1d(psi)), length=length, width=width,
                              vid=vid, s=s, d=np.full(n, float(d0)))
