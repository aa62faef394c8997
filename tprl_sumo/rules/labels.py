"""Atomic propositions (labels) of the traffic rules, computed from the world state of one ego every step.

`Labeler(vid, params).compute(world) -> dict[str, bool]` gives every atom of `KNOWN_ATOMS` for ego `vid`:
``dense, right, left, in_front, behind, sd_front, sd_rear, lane_change, rightmost_lane, speed_limit_ok,
braking_hard, faster_than_left``. With ``robust=True`` it also fills ``robustness`` (label -> SI margin, positive
when true, negative when false; docs/rules.md, "Label robustness"). The definitions (with formulas, parameters and
a worked example) are in docs/rules.md, "Labels (atomic propositions)"; in short:

* Footprint: the ego's oriented rectangle (length x width) at its centre (s, d), heading relative to the road
  ``psi - road_heading(s)``. Its longitudinal / lateral half extents are
  ``h_s = L/2 |cos a| + W/2 |sin a|`` and ``h_d = L/2 |sin a| + W/2 |cos a|``; it *occupies* lanes
  ``lane(d - h_d) .. lane(d + h_d)`` (lane k covers d in [(k - 1/2) w, (k + 1/2) w), clipped to the road).
* ``lane_change``: the footprint occupies two lanes or more (it straddles a lane boundary), or the centre's lane
  differs from the previous step's (an instantaneous lane jump, as SUMO's own lane changes make).
* ``rightmost_lane``: the lane of the centre is 0, or the lane to its right is not usable by a passenger car
  here or within ``lane_end_threshold`` ahead.
* ``dense``: at least ``dense_count`` other present vehicles have their centre within ``dense_radius``
  (Euclidean) of the ego's centre.
* relations, for other vehicles on the ego's route within ``relation_range`` of route distance (centre to
  centre; other routes count while on an edge of the ego's route): ``in_front`` /
  ``behind`` = one shares a lane with the ego's footprint and is ahead / behind; ``left`` / ``right`` = one
  occupies only lanes left / right of all the ego's lanes.
* ``sd_front`` / ``sd_rear``: in every lane the ego occupies, the bumper gap (along that lane) to the nearest
  vehicle ahead / behind in range is at least the safe distance
  ``max(0, v_f t_r + v_f^2 / (2 b_f) - v_l^2 / (2 b_l)) + min_safe_gap`` (follower f, leader l;
  `tprl_sumo.geometry.safe_distance`, re-exported here).
* ``speed_limit_ok``: speed <= ``speed_limit``; ``braking_hard``: acceleration <= -``brake_threshold``;
  ``faster_than_left``: a vehicle left of the ego within ``pass_range`` is slower than it by more than
  ``pass_speed_margin`` (the ego passes it on its right).

The per-step path is plain Python scalar arithmetic on `VehicleState` fields (no numpy, no allocation but the
returned dict): about 10 us per ego with one other vehicle on the 2-core test machine. Per-route lookup tables
(road heading, lane usability, repeated edges) are built once per `RouteGeometry`, from the SUMO net.
"""

from __future__ import annotations

import math
import weakref
from bisect import bisect_right
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from tprl_sumo.geometry import safe_distance
from tprl_sumo.ltl import KNOWN_ATOMS
from tprl_sumo.scenario import LabelParams
from tprl_sumo.sim.route import RouteGeometry, read_net

__all__ = ["Labeler", "LabelDetail", "compute_labels", "safe_distance", "route_tables", "RouteTables"]

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_INF = math.inf  # gap when there is no vehicle ahead / behind in a lane


# ----------------------------------------------------------------------------------------------------------------
# Per-route tables
# ----------------------------------------------------------------------------------------------------------------


class RouteTables:
    """Plain-Python lookup tables of one route geometry, for the per-step label path.

    * Road heading ``heading(s)`` [rad, unwrapped along the route]: the reference polyline's chord headings,
      blended linearly across each vertex over half the shorter adjacent chord. On a circle sampled with equal
      chords this is the exact tangent at vertices and chord midpoints; straights keep their exact heading.
      ``total_turn`` is the heading gained over one lap of a closed route (2 pi on the counter-clockwise oval).
    * Lane usability: ``unusable[k]`` lists the [a, b) intervals of s where lane k does not allow ``vclass``.
    * Repeated edges: ``occurrences[edge]`` lists the route positions of an edge that the route drives more
      than once per lap (the crossroad's test lap drives ``ring_NE`` and ``ring_WN`` twice), so a vehicle on
      such an edge can be related to the ego through the occurrence nearest to it.

    Args:
        geometry: the route.
        net_file: its SUMO net (for edge lengths and lane permissions).
        vclass: SUMO vehicle class whose lane permissions count (our vTypes are ``passenger``).
    """

    def __init__(self, geometry: RouteGeometry, net_file: str, vclass: str = "passenger") -> None:
        frame = geometry.frame
        pts = frame.points.tolist()
        self.s_nodes: list[float] = frame.s_nodes.tolist()
        m = len(pts) - 1  # segments
        seg = [math.hypot(pts[i + 1][0] - pts[i][0], pts[i + 1][1] - pts[i][1]) for i in range(m)]
        raw = [math.atan2(pts[i + 1][1] - pts[i][1], pts[i + 1][0] - pts[i][0]) for i in range(m)]
        hu = [raw[0]]
        for i in range(1, m):
            hu.append(hu[-1] + _wrap(raw[i] - raw[i - 1]))
        closed = geometry.closed
        total = hu[-1] + _wrap(raw[0] - raw[-1]) - hu[0] if closed else 0.0
        # half the heading jump at the start vertex of each segment (0 at an open route's ends) and blend widths
        dl = [0.0] * m
        bs = [0.0] * m
        for i in range(m):
            if i == 0 and not closed:
                continue
            prev_h = hu[i - 1] if i > 0 else hu[m - 1] - total
            prev_len = seg[i - 1] if i > 0 else seg[m - 1]
            dl[i] = 0.5 * (hu[i] - prev_h)
            bs[i] = 0.5 * min(prev_len, seg[i])
        self.seg_len = seg
        self.hu = hu
        self.dl = dl
        self.bs = bs
        self.dr = [dl[i + 1] if i + 1 < m else (dl[0] if closed else 0.0) for i in range(m)]
        self.be = [bs[i + 1] if i + 1 < m else (bs[0] if closed else 0.0) for i in range(m)]
        self.n_seg = m
        self.length = float(geometry.length)
        self.closed = closed
        self.total_turn = total
        self.n_lanes = geometry.n_lanes
        self.lane_width = float(geometry.lane_width)

        # route positions along s: start of each edge, end of its normal (non-junction) part
        net = read_net(str(net_file))
        edges = tuple(geometry.edges)
        starts = [float(x) for x in geometry.edge_start]
        n = len(edges)
        ends = [starts[i + 1] if i + 1 < n else self.length for i in range(n)]
        normal_end = []
        for i, e in enumerate(edges):
            shape = net.getEdge(e).getLane(0).getShape()
            ln = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(shape, shape[1:]))
            normal_end.append(min(starts[i] + ln, ends[i]))
        self.edges = edges
        self.edge_start = starts
        self.edge_end = ends
        self.edge_normal_end = normal_end
        self.next_edge = tuple(edges[(i + 1) % n] if (closed or i + 1 < n) else "" for i in range(n))
        occ: dict[str, list[int]] = {}
        for i, e in enumerate(edges):
            occ.setdefault(e, []).append(i)
        #: edge id -> its route positions (every edge of the route)
        self.positions: dict[str, tuple[int, ...]] = {e: tuple(v) for e, v in occ.items()}
        #: edge id -> route positions, only for edges the route drives more than once
        self.occurrences: dict[str, tuple[int, ...]] = {e: v for e, v in self.positions.items() if len(v) > 1}
        self.repeats = bool(self.occurrences)

        unusable: list[list[tuple[float, float]]] = []
        for k in range(self.n_lanes):
            iv: list[tuple[float, float]] = []
            for i, e in enumerate(edges):
                if not net.getEdge(e).getLane(k).allows(vclass):
                    if iv and abs(iv[-1][1] - starts[i]) < 1e-9:
                        iv[-1] = (iv[-1][0], ends[i])
                    else:
                        iv.append((starts[i], ends[i]))
            unusable.append(iv)
        self.unusable: list[list[tuple[float, float]]] = unusable

    def heading(self, s: float) -> float:
        """Road heading at route position s [rad], continuous along the route (unwrapped)."""
        s_nodes = self.s_nodes
        j = bisect_right(s_nodes, s) - 1
        j = 0 if j < 0 else (self.n_seg - 1 if j >= self.n_seg else j)
        t = s - s_nodes[j]
        h = self.hu[j]
        b = self.bs[j]
        if t < b:
            return h - self.dl[j] * (1.0 - t / b)
        r = self.seg_len[j] - t
        b = self.be[j]
        if r < b:
            return h + self.dr[j] * (1.0 - r / b)
        return h

    def position(self, s: float) -> int:
        """Route position (index into ``edges``) of the edge whose stretch of s contains ``s``."""
        i = bisect_right(self.edge_start, s) - 1
        return 0 if i < 0 else i

    def right_lane_ends(self, lane: int, s: float, threshold: float) -> bool:
        """True when lane ``lane - 1`` is unusable at s or becomes so within ``threshold`` [m] ahead."""
        intervals = self.unusable[lane - 1]
        if not intervals:
            return False
        length = self.length
        for a, b in intervals:
            if self.closed:
                if (a - s) % length <= threshold or (s - a) % length < b - a:
                    return True
            elif a <= s + threshold and s < b:
                return True
        return False


_TABLES: weakref.WeakKeyDictionary[RouteGeometry, RouteTables] = weakref.WeakKeyDictionary()


def route_tables(geometry: RouteGeometry, net_file: str, vclass: str = "passenger") -> RouteTables:
    """The (cached) `RouteTables` of a route geometry."""
    tab = _TABLES.get(geometry)
    if tab is None:
        tab = _TABLES[geometry] = RouteTables(geometry, net_file, vclass)
    return tab


def _wrap(a: float) -> float:
    """Angle into [-pi, pi) [rad]."""
    return (a + _PI) % _TWO_PI - _PI


# ----------------------------------------------------------------------------------------------------------------
# Labeler
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class LabelDetail:
    """The numbers behind the last labels of a `Labeler` (for debugging, tests and replay overlays).

    Gaps are bumper to bumper along the lane [m] (``inf``: no vehicle in range); ``*_required`` is the safe
    distance the gap was compared with [m] (0 without a vehicle). For several occupied lanes the lane with the
    smallest margin gap - required is reported.
    """

    lanes: tuple[int, int] = (0, 0)  #: lowest and highest lane the ego's footprint occupies
    half_length: float = 0.0  #: [m] longitudinal half extent of the footprint along the road
    half_width: float = 0.0  #: [m] lateral half extent of the footprint across the road
    n_near: int = 0  #: other vehicles within dense_radius
    front_id: str | None = None
    front_gap: float = _INF
    front_required: float = 0.0
    rear_id: str | None = None
    rear_gap: float = _INF
    rear_required: float = 0.0


class Labeler:
    """Computes the labels of one ego every step; holds its per-route tables and per-lane scratch space.

    Args:
        vid: the ego's vehicle id.
        params: label parameters (the scenario's ``labels`` section).
        net_file: the SUMO net of the routes (default: ``world.scenario.net_file`` at the first call).
        vclass: SUMO vehicle class for lane permissions (``rightmost_lane``).

    Call `reset()` at episode start (it forgets the previous step's lane, see ``lane_change``), then
    `compute(world)` once per simulation step while the ego is present. `detail` explains the last step.
    """

    __slots__ = (
        "vid", "params", "net_file", "vclass", "_geometry", "_tab", "_spec", "_dims", "_consts", "_prev_lane",
        "_front", "_frontq", "_frontid", "_rear", "_rearq", "_rearid", "_last", "robust", "robustness",
        "_extra",
    )

    def __init__(
        self, vid: str, params: LabelParams | None = None, *, net_file: str | None = None, vclass: str = "passenger",
        robust: bool = False,
    ) -> None:
        p = params if params is not None else LabelParams()
        if p.dense_radius <= 0 or p.relation_range <= 0 or p.ego_decel <= 0 or p.other_decel <= 0:
            raise ValueError(f"dense_radius, relation_range, ego_decel and other_decel must be > 0 (got {p!r})")
        if p.reaction_time < 0 or p.min_safe_gap < 0 or p.lane_end_threshold < 0 or p.dense_count < 1:
            raise ValueError(
                f"reaction_time, min_safe_gap, lane_end_threshold must be >= 0 and dense_count >= 1 (got {p!r})"
            )
        self.vid = vid
        self.params = p
        self.net_file = None if net_file is None else str(net_file)
        self.vclass = vclass
        self._geometry: RouteGeometry | None = None
        self._tab: RouteTables | None = None
        self._spec: Any = None
        self._dims = (0.0, 0.0)
        # follower's braking b_f = ego_decel (the ego for sd_front, the vehicle behind for sd_rear); leader's
        # b_l = other_decel (the vehicle ahead for sd_front, the ego for sd_rear)
        self._consts = (
            p.dense_radius * p.dense_radius, p.relation_range, p.reaction_time, p.ego_decel,
            p.other_decel, p.min_safe_gap, p.dense_count, p.lane_end_threshold,
        )
        self._front: list[float] = []
        self._frontq: list[float] = []
        self._frontid: list[Any] = []
        self._rear: list[float] = []
        self._rearq: list[float] = []
        self._rearid: list[Any] = []
        self._last: tuple | None = None
        self._prev_lane = -1
        self._extra = (p.speed_limit, -p.brake_threshold, p.pass_range, p.pass_speed_margin)
        #: also compute the robustness of every label at each `compute` (into `robustness`)
        self.robust: bool = bool(robust)
        #: label -> robustness of the last `compute` (robust labelers only; docs/rules.md, "Label robustness")
        self.robustness: dict[str, float] = {}

    def reset(self) -> None:
        """Start a new episode: no previous lane (``lane_change`` looks at the footprint only at the first step)."""
        self._prev_lane = -1
        self._last = None

    def tables(self, geometry: RouteGeometry, world: Any = None) -> RouteTables:
        """Route tables for ``geometry`` (built from the net on first use)."""
        if self.net_file is None:
            if world is None:
                raise ValueError("Labeler needs net_file (or a world with scenario.net_file) to build route tables")
            self.net_file = str(world.scenario.net_file)
        return route_tables(geometry, self.net_file, self.vclass)

    def _bind(self, geometry: RouteGeometry, world: Any) -> RouteTables:
        tab = self.tables(geometry, world)
        self._geometry = geometry
        self._tab = tab
        n = tab.n_lanes
        self._front = [_INF] * n
        self._frontq = [0.0] * n
        self._frontid = [None] * n
        self._rear = [_INF] * n
        self._rearq = [0.0] * n
        self._rearid = [None] * n
        return tab

    def compute(self, world: Any) -> dict[str, bool]:
        """Labels of the ego in the current world state (``world.states`` maps ids to `VehicleState`).

        Raises ``ValueError`` when the ego is not present (not departed yet, or arrived).
        """
        states: Mapping[str, Any] = world.states
        ego = states[self.vid]
        if not ego.present:
            raise ValueError(f"ego {self.vid!r} is not present (not departed yet, or arrived): no labels")
        g = ego.geometry
        tab = self._tab if g is self._geometry else self._bind(g, world)
        assert tab is not None  # bound together with its geometry
        spec = ego.spec
        if spec is not self._spec:
            self._spec = spec
            self._dims = (0.5 * spec.length, 0.5 * spec.width)
        hl, hw = self._dims
        r2, rng, tr, bf, bl, mg, count, thr = self._consts
        floor = math.floor
        cos = math.cos
        sin = math.sin
        w = tab.lane_width
        top = tab.n_lanes - 1
        length = tab.length
        closed = tab.closed
        half_lap = 0.5 * length
        total_turn = tab.total_turn
        s_nodes, n_seg, hu, dl, bs, dr, be, seg_len = (
            tab.s_nodes, tab.n_seg, tab.hu, tab.dl, tab.bs, tab.dr, tab.be, tab.seg_len
        )

        # ego footprint: heading relative to the road, half extents, occupied lanes
        es = ego.s
        ed = ego.d
        j = bisect_right(s_nodes, es) - 1
        j = 0 if j < 0 else (n_seg - 1 if j >= n_seg else j)
        t = es - s_nodes[j]
        he = hu[j]
        if t < bs[j]:
            he -= dl[j] * (1.0 - t / bs[j])
        elif seg_len[j] - t < be[j]:
            he += dr[j] * (1.0 - (seg_len[j] - t) / be[j])
        a = ego.psi - he  # only |cos|, |sin| are used: no wrapping needed
        ca = cos(a)
        sa = sin(a)
        if ca < 0.0:
            ca = -ca
        if sa < 0.0:
            sa = -sa
        e_hs = hl * ca + hw * sa
        e_hd = hl * sa + hw * ca
        lo = floor((ed - e_hd) / w + 0.5)
        hi = floor((ed + e_hd) / w + 0.5)
        lo = 0 if lo < 0 else (top if lo > top else lo)
        hi = 0 if hi < 0 else (top if hi > top else hi)
        lane = ego.lane
        prev = self._prev_lane
        self._prev_lane = lane
        # an instantaneous lane jump (SUMO's own lane changes without the sublane model) also crosses a boundary
        lane_change = hi > lo or (prev >= 0 and prev != lane)
        if prev >= 0:  # the lanes crossed since the previous step count as occupied
            if prev < lo:
                lo = prev
            elif prev > hi:
                hi = prev
        rightmost = lane <= 0 or tab.right_lane_ends(lane, es, thr)

        front = self._front
        frontq = self._frontq
        frontid = self._frontid
        rear = self._rear
        rearq = self._rearq
        rearid = self._rearid
        front[lo] = rear[lo] = front[hi] = rear[hi] = _INF
        if hi - lo > 1:
            for k in range(lo + 1, hi):
                front[k] = rear[k] = _INF

        ex = ego.x
        ey = ego.y
        v_ego = ego.speed
        repeats = tab.repeats
        near = 0
        in_front = behind = left = right = False
        v_limit, a_hard, pass_rng, pass_margin = self._extra
        faster_left = False
        robust = self.robust
        if robust:
            dists: list[float] = []
            r_front = r_behind = r_left = r_right = r_fast = -_INF
        for o in states.values():
            if o is ego or not o.present:
                continue
            dx = o.x - ex
            dy = o.y - ey
            if robust:
                dists.append(dx * dx + dy * dy)
            if dx * dx + dy * dy <= r2:
                near += 1
            # the other vehicle on the ego's route: route gap ds [m] (centre to centre, + = ahead), its s and d
            # (turn: heading offset when the shortest way from the ego to it crosses the start of a closed lap)
            if o.geometry is g and not repeats:
                os_ = o.s
                ds = os_ - es
                turn = 0.0
                if closed:
                    if ds > half_lap:
                        ds -= length
                        turn = -total_turn
                    elif ds < -half_lap:
                        ds += length
                        turn = total_turn
                od = o.d
            else:
                rel = self._relate(o, g, tab, es, world)
                if rel is None:
                    continue
                ds, os_, od, turn = rel
            if ds > rng or ds < -rng:
                continue
            j = bisect_right(s_nodes, os_) - 1
            j = 0 if j < 0 else (n_seg - 1 if j >= n_seg else j)
            t = os_ - s_nodes[j]
            ho = hu[j]
            if t < bs[j]:
                ho -= dl[j] * (1.0 - t / bs[j])
            elif seg_len[j] - t < be[j]:
                ho += dr[j] * (1.0 - (seg_len[j] - t) / be[j])
            b = o.psi - ho
            cb = cos(b)
            sb = sin(b)
            v_long = o.speed * cb  # its speed along the ego's road (a crossing or oncoming one counts as 0)
            if cb < 0.0:
                cb = -cb
                v_long = 0.0
            if sb < 0.0:
                sb = -sb
            ospec = o.spec
            ol = 0.5 * ospec.length
            ow = 0.5 * ospec.width
            o_hd = ol * sb + ow * cb
            olo = floor((od - o_hd) / w + 0.5)
            ohi = floor((od + o_hd) / w + 0.5)
            olo = 0 if olo < 0 else (top if olo > top else olo)
            ohi = 0 if ohi < 0 else (top if ohi > top else ohi)
            ads = ds if ds >= 0.0 else -ds
            passing = olo > hi and ads <= pass_rng and v_ego - v_long > pass_margin
            if robust:
                # lane relations are discrete: their lateral margin is the lane count past the relation - 1/2 [m]
                in_rng = rng - ads
                lat = ((olo - hi) - 0.5) * w
                c = lat if lat < in_rng else in_rng
                if c > r_left:
                    r_left = c
                c2 = min(c, pass_rng - ads, (v_ego - v_long) - pass_margin)
                if c2 > r_fast:
                    r_fast = c2
                lat = ((lo - ohi) - 0.5) * w
                c = lat if lat < in_rng else in_rng
                if c > r_right:
                    r_right = c
                share = ((hi if hi < ohi else ohi) - (lo if lo > olo else olo) + 0.5) * w
                c = share if share < in_rng else in_rng
                c1 = c if c < ds else ds
                if c1 > r_front:
                    r_front = c1
                c1 = c if c < -ds else -ds
                if c1 > r_behind:
                    r_behind = c1
            if ohi < lo:
                right = True
                continue
            if olo > hi:
                left = True
                if passing:
                    faster_left = True
                continue
            # shares a lane with the ego: ahead or behind; the bumper gap along each shared lane k is
            # ds - d_k * (heading change of the road between the centres) - both half lengths
            o_hs = ol * cb + ow * sb
            dh = ho - he + turn
            k0 = lo if lo > olo else olo
            k1 = hi if hi < ohi else ohi
            if ds >= 0.0:
                in_front = True
                need = safe_distance(v_ego, v_long, tr, bf, bl, mg)
                for k in range(k0, k1 + 1):
                    gap = ds - k * w * dh - e_hs - o_hs
                    if gap < front[k]:  # the nearest vehicle ahead in lane k is the one that counts
                        front[k] = gap
                        frontq[k] = need
                        frontid[k] = o
            else:
                behind = True
                v_f = o.speed
                need = safe_distance(v_f, v_ego, tr, bf, bl, mg)
                for k in range(k0, k1 + 1):
                    gap = k * w * dh - ds - e_hs - o_hs
                    if gap < rear[k]:
                        rear[k] = gap
                        rearq[k] = need
                        rearid[k] = o

        sd_front = front[lo] >= frontq[lo] and front[hi] >= frontq[hi]
        sd_rear = rear[lo] >= rearq[lo] and rear[hi] >= rearq[hi]
        if hi - lo > 1:
            for k in range(lo + 1, hi):
                if front[k] < frontq[k]:
                    sd_front = False
                if rear[k] < rearq[k]:
                    sd_rear = False
        self._last = (lo, hi, e_hs, e_hd, near)
        accel = ego.accel
        if robust:
            self._robustness(
                ego, tab, lane, prev, e_hd, lo, hi, rightmost, dists,
                (r_front, r_behind, r_left, r_right, r_fast), accel,
            )
        return {
            "dense": near >= count,
            "right": right,
            "left": left,
            "in_front": in_front,
            "behind": behind,
            "sd_front": sd_front,
            "sd_rear": sd_rear,
            "lane_change": lane_change,
            "rightmost_lane": rightmost,
            "speed_limit_ok": v_ego <= v_limit,
            "braking_hard": accel <= a_hard,
            "faster_than_left": faster_left,
        }

    def _robustness(
        self, ego: Any, tab: RouteTables, lane: int, prev: int, e_hd: float, lo: int, hi: int, rightmost: bool,
        dists: list[float], relations: tuple[float, float, float, float, float], accel: float,
    ) -> None:
        """The robustness of every label of this step, into ``self.robustness`` (definitions: docs/rules.md).

        Each value has the sign of its label (positive: true, negative: false, zero: at the boundary) and is
        clipped to +-relation_range in its unit ([m], [m/s] or [m/s^2]).
        """
        p = self.params
        cap = p.relation_range
        w = tab.lane_width
        ed = ego.d
        out: dict[str, float] = {}
        # dense: r_dense - (distance to the dense_count-th nearest vehicle), as (r^2 - d^2) / (r + d) so that its
        # sign is exactly that of the label's test d^2 <= r^2
        if len(dists) >= p.dense_count:
            d2 = min(dists) if p.dense_count == 1 else sorted(dists)[p.dense_count - 1]
            r = p.dense_radius
            out["dense"] = (r * r - d2) / (r + math.sqrt(d2))
        else:
            out["dense"] = -_INF
        r_front, r_behind, r_left, r_right, r_fast = relations
        out["in_front"] = r_front
        out["behind"] = r_behind
        out["left"] = r_left
        out["right"] = r_right
        out["faster_than_left"] = r_fast
        # sd_front / sd_rear: the smallest gap - required safe distance over the occupied lanes [m]
        front, frontq, rear, rearq = self._front, self._frontq, self._rear, self._rearq
        if lo == hi:
            out["sd_front"] = front[lo] - frontq[lo]
            out["sd_rear"] = rear[lo] - rearq[lo]
        else:
            out["sd_front"] = min([front[k] - frontq[k] for k in range(lo, hi + 1)])
            out["sd_rear"] = min([rear[k] - rearq[k] for k in range(lo, hi + 1)])
        # lane_change: how far the footprint reaches over a lane boundary (negative: the distance to the nearest
        # one); after a lane jump at least how far the centre is past the boundary it crossed
        top = tab.n_lanes - 1
        lower, upper = ed - e_hd, ed + e_hd
        straddle = -_INF
        for k in range(top):
            b = (k + 0.5) * w
            c = upper - b if upper - b < b - lower else b - lower
            if c > straddle:
                straddle = c
        if prev >= 0 and prev != lane:
            b = (lane - 0.5) * w if lane > prev else (lane + 0.5) * w
            jump = ed - b if lane > prev else b - ed
            straddle = max(straddle, jump, 0.0)
        out["lane_change"] = straddle
        # rightmost_lane: how far the centre is right of the boundary of lane 0 (or of its own lane, when the lane
        # to its right is closed to the car)
        if lane <= 0:
            out["rightmost_lane"] = 0.5 * w - ed
        elif rightmost:
            out["rightmost_lane"] = max((lane + 0.5) * w - ed, 0.0)
        else:
            out["rightmost_lane"] = 0.5 * w - ed
        out["speed_limit_ok"] = p.speed_limit - ego.speed
        out["braking_hard"] = -p.brake_threshold - accel
        ncap = -cap
        self.robustness = {
            name: (cap if value > cap else (ncap if value < ncap else value)) for name, value in out.items()
        }

    @property
    def detail(self) -> LabelDetail:
        """The numbers behind the last `compute` (built on access; empty before the first call)."""
        if self._last is None:
            return LabelDetail()
        lo, hi, e_hs, e_hd, near = self._last
        f_id, f_gap, f_req = _worst(self._front, self._frontq, self._frontid, lo, hi)
        r_id, r_gap, r_req = _worst(self._rear, self._rearq, self._rearid, lo, hi)
        return LabelDetail(
            lanes=(lo, hi), half_length=e_hs, half_width=e_hd, n_near=near, front_id=f_id, front_gap=f_gap,
            front_required=f_req, rear_id=r_id, rear_gap=r_gap, rear_required=r_req,
        )

    def _relate(
        self, o: Any, g: RouteGeometry, tab: RouteTables, es: float, world: Any
    ) -> tuple[float, float, float, float] | None:
        """(ds, s, d, turn) of vehicle ``o`` on the ego's route via a shared edge, or None when it is not on it.

        Same route: its own position, or another occurrence of the same edge if that is nearer to the ego.
        Another route: the occurrence (in the ego's route) of the edge it is on that is nearest to the ego; in a
        junction only when the ego's route takes the same connection there (same edge before and after).
        ``turn`` is the road-heading offset to add when the shortest way crosses the start of a closed lap.
        """
        length = tab.length
        closed = tab.closed
        half_lap = 0.5 * length
        og = o.geometry
        same = og is g
        otab = tab if same else self.tables(og, world)
        i = otab.position(o.s)
        edge = otab.edges[i]
        offset = o.s - otab.edge_start[i]
        in_junction = o.s >= otab.edge_normal_end[i] - 1e-9
        nxt = otab.next_edge[i]
        cands = tab.occurrences.get(edge, (i,)) if same else tab.positions.get(edge)
        if cands is None:
            return None
        best = None
        for j in cands:
            if (j != i or not same) and in_junction and tab.next_edge[j] != nxt:
                continue
            s_c = tab.edge_start[j] + offset
            if closed:
                s_c %= length
            ds = s_c - es
            turn = 0.0
            if closed:
                if ds > half_lap:
                    ds -= length
                    turn = -tab.total_turn
                elif ds < -half_lap:
                    ds += length
                    turn = tab.total_turn
            if best is None or abs(ds) < abs(best[0]):
                best = (ds, s_c, o.d, turn)
        return best


def _worst(gaps: list[float], reqs: list[float], ids: list[Any], lo: int, hi: int) -> tuple[str | None, float, float]:
    """(vehicle id, gap, required) of the lane with the smallest margin among lanes lo..hi."""
    best_k = -1
    for k in range(lo, hi + 1):
        if gaps[k] < _INF and (best_k < 0 or gaps[k] - reqs[k] < gaps[best_k] - reqs[best_k]):
            best_k = k
    if best_k < 0:
        return None, _INF, 0.0
    return ids[best_k].id, gaps[best_k], reqs[best_k]


def compute_labels(world: Any, vid: str, params: LabelParams | None = None) -> dict[str, bool]:
    """One-shot labels of ego ``vid`` (builds a `Labeler`; keep one per ego for repeated calls)."""
    return Labeler(vid, params if params is not None else world.scenario.labels).compute(world)


_LABEL_NAMES = ("dense", "right", "left", "in_front", "behind", "sd_front", "sd_rear", "lane_change",
                "rightmost_lane", "speed_limit_ok", "braking_hard", "faster_than_left")
if frozenset(_LABEL_NAMES) != KNOWN_ATOMS:  # pragma: no cover - guards against the atom list drifting
    raise ImportError(f"labels.py computes {sorted(_LABEL_NAMES)} but KNOWN_ATOMS is {sorted(KNOWN_ATOMS)}")
