"""Frenet frame along a polyline: (x, y) <-> (s, d), vectorised with numpy.

The reference line of a route is the centre line of its rightmost lane (lane 0), chained through the junction
internal lanes; `s` is the arc length along it [m] and `d` the signed lateral offset [m], positive to the left
(SUMO's `getLateralLanePosition` convention). On a closed loop `s` wraps modulo the lap length.
"""

from __future__ import annotations

import bisect
import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["FrenetFrame"]

_PAD = 3  # segments of padding at both ends of a loop's segment list (the search window is centre +- 3)


class FrenetFrame:
    """Arc-length parametrisation of a polyline, with projection and its inverse.

    Args:
        xy: (n, 2) polyline vertices [m], finite. Consecutive duplicates are dropped; at least 2 distinct
            points must remain (ValueError otherwise).
        closed: the line is a loop; the last vertex connects back to the first and `s` wraps.
    """

    def __init__(self, xy: ArrayLike, closed: bool = False) -> None:
        pts = np.asarray(xy, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"FrenetFrame needs an (n>=2, 2) polyline, got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("FrenetFrame polyline contains non-finite coordinates")
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
        pts = pts[keep]
        if closed and np.linalg.norm(pts[-1] - pts[0]) > 1e-9:
            pts = np.vstack([pts, pts[:1]])
        if len(pts) < 2:
            raise ValueError("FrenetFrame polyline has fewer than 2 distinct points")
        self.closed = closed
        self.points = pts
        self._a = pts[:-1]
        seg = np.diff(pts, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._dir = seg / self._seg_len[:, None]
        self.s_nodes = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length = float(self.s_nodes[-1])
        self._heading_seg = np.arctan2(self._dir[:, 1], self._dir[:, 0])
        # curvature per segment [1/m]: heading change over a +-0.2 m window (robust to short segments)
        mid = self.s_nodes[:-1] + 0.5 * self._seg_len
        self._kappa_seg = np.asarray(self.curvature(mid, window=0.4), dtype=float)
        # plain-Python copies for the scalar fast path (one vehicle per call, every simulation step)
        self._py = (
            self._a[:, 0].tolist(), self._a[:, 1].tolist(), self._dir[:, 0].tolist(), self._dir[:, 1].tolist(),
            self._seg_len.tolist(), self.s_nodes.tolist(),
        )
        self._kappa_py = self._kappa_seg.tolist()
        self._hseg = self._heading_seg.tolist()
        # per-segment (ax, ay, ux, uy, length) tuples for `project_point` (one index instead of five); on a loop
        # the list is extended by _PAD segments at both ends (index k + _PAD = segment k mod n) so the search
        # window needs no modulo
        n = len(self._a)
        segs = list(zip(*self._py[:5]))
        self._n_seg = n
        self._segs = [segs[k % n] for k in range(-_PAD, n + _PAD)] if closed else segs
        # components of the arrays for `xy` (contiguous, so one fancy index each)
        self._ax, self._ay = self._a[:, 0].copy(), self._a[:, 1].copy()
        self._ux, self._uy = self._dir[:, 0].copy(), self._dir[:, 1].copy()

    # ------------------------------------------------------------------ queries
    @overload
    def wrap(self, s: float) -> float: ...
    @overload
    def wrap(self, s: np.ndarray) -> np.ndarray: ...

    def wrap(self, s: np.ndarray | float) -> np.ndarray | float:
        """Map s into [0, length) on a loop; clip to [0, length] otherwise [m]."""
        if self.closed:
            if type(s) is float:  # the per-step scalar path: Python's float % is np.mod's (fmod, sign fix-up)
                return np.float64(s % self.length)
            return np.mod(s, self.length)
        return np.clip(s, 0.0, self.length)

    @overload
    def signed_gap(self, s_from: float, s_to: float) -> float: ...
    @overload
    def signed_gap(self, s_from: np.ndarray | float, s_to: np.ndarray | float) -> np.ndarray | float: ...

    def signed_gap(self, s_from: np.ndarray | float, s_to: np.ndarray | float) -> np.ndarray | float:
        """Longitudinal distance from `s_from` to `s_to` [m]; on a loop the shortest signed one."""
        if isinstance(s_from, float) and isinstance(s_to, float):
            ds = s_to - s_from
            if self.closed:
                ds = (ds + 0.5 * self.length) % self.length - 0.5 * self.length
            return ds
        ds = np.asarray(s_to, dtype=float) - np.asarray(s_from, dtype=float)
        if self.closed:
            ds = np.mod(ds + 0.5 * self.length, self.length) - 0.5 * self.length
        return ds if np.ndim(ds) else float(ds)

    def project_point(self, x: float, y: float, s_hint: float) -> tuple[float, float]:
        """Scalar projection near `s_hint` (a local search over neighbouring segments) -> (s, d) [m].

        About 20x cheaper than `project` for one point; used to track vehicles step by step. The search
        re-centres until the closest segment is inside its window, so any hint on the right branch works.
        """
        s0 = self._py[5]
        n = self._n_seg
        segs = self._segs
        length = self.length
        closed = self.closed
        centre = bisect.bisect_right(s0, s_hint % length if closed else s_hint) - 1
        centre = 0 if centre < 0 else (n - 1 if centre > n - 1 else centre)
        # the window centre-3 .. centre+3, in that order; the first strictly closer segment wins (by 1e-15).
        # On a loop, segment k is k mod n and the centre is kept in [0, n) (shifting a window by n visits the
        # same segments in the same order), so k + _PAD indexes the padded list directly.
        # (Per-step hot path, ~5 calls a step: the window is a slice iterated directly, and the bar a segment
        # must beat, best_d2 - 1e-15, is kept instead of recomputed: the same comparisons on the same floats.)
        for _ in range(64):
            if closed:
                lo = centre - 3
                window = segs[lo + _PAD : centre + 4 + _PAD]
            else:
                lo = centre - 3 if centre > 3 else 0
                window = segs[lo : centre + 4]
            bar = math.inf  # best_d2 - 1e-15 (inf - 1e-15 == inf)
            best_k = 0
            best_t = best_d = 0.0
            k = lo
            for ax, ay, ux, uy, ln in window:
                rx = x - ax
                ry = y - ay
                t = rx * ux + ry * uy
                if t < 0.0:
                    t = 0.0
                elif t > ln:
                    t = ln
                ex = rx - t * ux
                ey = ry - t * uy
                dist2 = ex * ex + ey * ey
                if dist2 < bar:
                    bar, best_k, best_t, best_d = dist2 - 1e-15, k, t, ux * ry - uy * rx
                k += 1
            if -3 < best_k - centre < 3 or (not closed and (best_k == 0 or best_k == n - 1)):
                break
            centre = best_k % n if closed else best_k
        j = best_k % n if closed else best_k
        s = s0[j] + best_t
        if closed and s >= length:
            s -= length
        return s, best_d

    def _segment_at(self, s: float) -> tuple[int, float]:
        """The polyline segment holding arc length s (wrapped on loops, clamped on open paths) and the distance
        along it [m]."""
        s0 = self._py[5]
        if self.closed:
            s = s % self.length
        else:
            s = 0.0 if s < 0.0 else (self.length if s > self.length else s)
        n = len(self._py[0])  # segments (s0 may hold the end point too)
        j = bisect.bisect_right(s0, s) - 1
        j = 0 if j < 0 else (n - 1 if j >= n else j)
        return j, s - s0[j]

    def _smooth_heading(self, j: int, t: float) -> float:
        """Heading at distance t along segment j, interpolated between the tangents of neighbouring segments
        (midpoint to midpoint) [rad]."""
        ln, hseg = self._py[4], self._hseg
        n = len(ln)
        h = hseg[j]
        half = 0.5 * ln[j]
        k = j - 1 if t < half else j + 1
        if self.closed:
            k %= n
        if 0 <= k < n:
            dh = (hseg[k] - h + math.pi) % (2.0 * math.pi) - math.pi
            w = (half - t) / (half + 0.5 * ln[k]) if k == (j - 1) % n else (t - half) / (half + 0.5 * ln[k])
            h += dh * w
        return h

    def pose_at(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """Scalar (x, y, heading) at (s, d) [m, m, rad]: the fast path of `xy` + `heading` for one point.

        The heading is interpolated linearly between the tangents of neighbouring segments (midpoint to
        midpoint), so it turns smoothly along arcs instead of in steps of the polyline's angle.
        """
        ax, ay, ux, uy = self._py[:4]
        j, t = self._segment_at(s)
        cx, cy = ux[j], uy[j]
        return ax[j] + cx * t - cy * d, ay[j] + cy * t + cx * d, self._smooth_heading(j, t)

    def heading_at(self, s: float) -> float:
        """Scalar smooth heading at s [rad]: `pose_at(s)[2]` without computing the position."""
        return self._smooth_heading(*self._segment_at(s))

    def path_points(self, s: list[float], d: float, lookahead: float = 0.0) -> list[tuple[float, float, float]]:
        """Plain-float `xy(s, d)` with the segment tangent `heading(s + lookahead)`, per point: [(x, y, psi)].

        The same arithmetic as the vectorised forms, without numpy's per-call overhead (a few dozen points per
        call: predictions and references every step).
        """
        ax, ay, ux, uy, ln, s0 = self._py
        hseg = self._hseg
        length, closed = self.length, self.closed
        last = len(ax) - 1
        bisect_right = bisect.bisect_right
        out = []
        for sk in s:
            w = sk % length if closed else (0.0 if sk < 0.0 else (length if sk > length else sk))
            j = bisect_right(s0, w) - 1
            j = 0 if j < 0 else (last if j > last else j)
            t = w - s0[j]
            if lookahead:
                sh = sk + lookahead
                w = sh % length if closed else (0.0 if sh < 0.0 else (length if sh > length else sh))
                i = bisect_right(s0, w) - 1
                psi = hseg[0 if i < 0 else (last if i > last else i)]
            else:
                psi = hseg[j]
            out.append((ax[j] + ux[j] * t - uy[j] * d, ay[j] + uy[j] * t + ux[j] * d, psi))
        return out

    def curvature_at(self, s: float) -> float:
        """Scalar signed curvature at s [1/m] (precomputed per segment; left turn > 0)."""
        s0 = self._py[5]
        j = bisect.bisect_right(s0, s % self.length if self.closed else s) - 1
        return self._kappa_py[0 if j < 0 else (len(self._kappa_py) - 1 if j >= len(self._kappa_py) else j)]

    def _segment(self, s: np.ndarray) -> np.ndarray:
        # minimum/maximum rather than np.clip: same result, a third of the call overhead on short arrays
        return np.minimum(np.maximum(np.searchsorted(self.s_nodes, s, side="right") - 1, 0), len(self._a) - 1)

    def xy(self, s: np.ndarray | float, d: np.ndarray | float = 0.0) -> np.ndarray:
        """Cartesian points at (s, d) [m]; shape (..., 2)."""
        s = self.wrap(np.asarray(s, dtype=float))
        d = np.asarray(d, dtype=float)
        i = self._segment(s)
        t = s - self.s_nodes[i]
        ux, uy = self._ux[i], self._uy[i]
        # base + normal * d with normal = (-uy, ux): a + u t + (-uy) d == a + u t - uy d exactly
        out = np.empty(np.broadcast_shapes(s.shape, d.shape) + (2,))
        out[..., 0] = self._ax[i] + ux * t - uy * d
        out[..., 1] = self._ay[i] + uy * t + ux * d
        return out

    def heading(self, s: np.ndarray | float) -> np.ndarray | float:
        """Tangent heading at s [rad, CCW from +x], piecewise constant per segment."""
        out = self._heading_seg[self._segment(self.wrap(np.asarray(s, dtype=float)))]
        return out if np.ndim(out) else float(out)

    def poses(self, s: np.ndarray | float, d: np.ndarray | float = 0.0, extend: bool = False) -> np.ndarray:
        """Poses [x, y, psi] at (s, d) [m, m, rad]; shape (..., 3). The vectorised `pose_at`.

        Headings are interpolated as in `pose_at` (linearly between neighbouring segment tangents, midpoint
        to midpoint), so a reference sampled along a finely discretised curve turns smoothly; `heading`'s
        per-segment steps would make a tracking controller's heading term chatter. With `extend`, an open
        line continues straight along its first/last segment beyond its ends (s < 0 or s > length) instead
        of clipping, so a prediction horizon that runs off the end keeps advancing. Loops always wrap.
        """
        s_arr = np.asarray(s, dtype=float)
        d_arr = np.asarray(d, dtype=float)
        if self.closed:
            s_arr = np.mod(s_arr, self.length)
        elif not extend:
            s_arr = np.minimum(np.maximum(s_arr, 0.0), self.length)
        n = len(self._a)
        j = self._segment(s_arr)
        t = s_arr - self.s_nodes[j]  # unclipped on the end segments of an extended open line
        ln = self._seg_len
        half = 0.5 * ln[j]
        before = t < half
        k = j + 1 - 2 * before  # the neighbour whose midpoint the heading blends towards
        w = np.abs(t - half)
        if self.closed:
            k %= n
        else:  # no neighbour beyond the ends: the outer halves of the end segments keep their tangent
            inside = (k >= 0) & (k < n)
            k = np.minimum(np.maximum(k, 0), n - 1)
            w *= inside
        h = self._heading_seg[j]
        dh = np.mod(self._heading_seg[k] - h + math.pi, 2.0 * math.pi) - math.pi
        a = self._a[j]
        u = self._dir[j]
        out = np.empty(np.broadcast_shapes(s_arr.shape, d_arr.shape) + (3,))
        out[..., 0] = a[..., 0] + u[..., 0] * t - u[..., 1] * d_arr
        out[..., 1] = a[..., 1] + u[..., 1] * t + u[..., 0] * d_arr
        out[..., 2] = h + dh * (w / (half + 0.5 * ln[k]))
        return out

    def curvature(self, s: np.ndarray | float, window: float = 0.2) -> np.ndarray | float:
        """Signed curvature [1/m] from the heading change over +-window/2 around s (left turn > 0)."""
        s = np.asarray(s, dtype=float)
        h0 = self.heading(s - 0.5 * window)
        h1 = self.heading(s + 0.5 * window)
        out = np.angle(np.exp(1j * (np.asarray(h1) - np.asarray(h0)))) / window
        return out if np.ndim(out) else float(out)

    @overload
    def project(self, x: float, y: float, s_hint: float | None = None, window: float = 5.0,
                extend: bool = False) -> tuple[float, float]: ...
    @overload
    def project(self, x: np.ndarray | float, y: np.ndarray | float, s_hint: float | None = None,
                window: float = 5.0, extend: bool = False) -> tuple[np.ndarray | float, np.ndarray | float]: ...

    def project(
        self,
        x: np.ndarray | float,
        y: np.ndarray | float,
        s_hint: float | None = None,
        window: float = 5.0,
        extend: bool = False,
    ) -> tuple[np.ndarray | float, np.ndarray | float]:
        """Closest-point projection of points onto the line: returns (s, d) [m].

        With `s_hint`, only segments within +-window [m] of the hint are searched (cheap for long routes);
        without it, all segments are. With `extend` (open lines only, the inverse of `poses(..., extend=True)`),
        points before the start or past the end project onto the straight extensions of the end segments
        (s < 0 or s > length) instead of onto the end points.
        """
        px = np.asarray(x, dtype=float)
        py = np.asarray(y, dtype=float)
        scalar = px.ndim == 0 and py.ndim == 0
        if scalar:
            p = np.array([[float(px), float(py)]])
        else:
            p = np.stack(np.broadcast_arrays(px, py), axis=-1).reshape(-1, 2)
        n_seg = len(self._a)
        # searched segments: a contiguous range (first, first + count) where possible (slices, no copies)
        idx: np.ndarray | None = None
        first = 0
        if s_hint is None:
            sel: slice | np.ndarray = slice(0, n_seg)
        else:
            lo, hi = s_hint - window, s_hint + window
            if self.closed:
                lo_w, hi_w = lo % self.length, hi % self.length
                s0 = self.s_nodes[:-1]
                s1 = self.s_nodes[1:]
                if hi - lo >= self.length:
                    mask = np.ones(n_seg, dtype=bool)
                elif lo_w <= hi_w:
                    mask = (s1 >= lo_w) & (s0 <= hi_w)
                else:
                    mask = (s1 >= lo_w) | (s0 <= hi_w)
                idx = np.nonzero(mask)[0]
                sel = idx
            else:
                first = int(self._segment(np.array(max(lo, 0.0))))
                sel = slice(first, int(self._segment(np.array(min(hi, self.length)))) + 1)
        a = self._a[sel]
        u = self._dir[sel]
        ln = self._seg_len[sel]
        rel = p[:, None, :] - a[None, :, :]
        if extend and not self.closed:  # open line: `sel` is the slice (first, first + len(ln))
            t_lo = np.zeros(len(ln))
            t_hi = ln.copy()
            if first == 0:
                t_lo[0] = -np.inf
            if first + len(ln) == n_seg:
                t_hi[-1] = np.inf
            t = np.clip(np.einsum("mnk,nk->mn", rel, u), t_lo[None, :], t_hi[None, :])
        else:
            t = np.clip(np.einsum("mnk,nk->mn", rel, u), 0.0, ln[None, :])
        foot = a[None, :, :] + u[None, :, :] * t[..., None]
        diff = p[:, None, :] - foot
        dist2 = np.einsum("mnk,mnk->mn", diff, diff)
        j = np.argmin(dist2, axis=1)
        rows = np.arange(len(p))
        seg = idx[j] if idx is not None else first + j
        s = self.s_nodes[seg] + t[rows, j]
        r = rel[rows, j]
        d = u[j, 0] * r[:, 1] - u[j, 1] * r[:, 0]
        if self.closed:
            s = np.mod(s, self.length)
        if scalar:
            return float(s[0]), float(d[0])
        shape = np.broadcast_shapes(px.shape, py.shape)
        return s.reshape(shape), d.reshape(shape)
