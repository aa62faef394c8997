"""Built-in nets: reproducible build, dimensions, route connectivity, drivable junction geometry, scaling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sumolib

from tprl_sumo import nets

OVAL_R, OVAL_STRAIGHT, LANE_W = 2.5, 10.0, 0.5
MIN_TURN_RADIUS = 0.7  # required on every internal lane (model car: 0.6 m)


def _read(path):
    return sumolib.net.readNet(str(path), withInternal=True)


def _normal_edges(net):
    return [e for e in net.getEdges(withInternal=False) if e.getFunction() != "internal"]


def _shape_len(shape):
    return sum(math.dist(a, b) for a, b in zip(shape, shape[1:]))


def _min_radius(shape, win=0.3, ds=0.01):
    """Smallest circumradius of point triples (s - win/2, s, s + win/2) along the resampled polyline."""
    p = np.asarray(shape, dtype=float)[:, :2]
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    t = np.arange(0.0, s[-1], ds)
    q = np.c_[np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])]
    k = int(round(win / 2 / ds))
    if len(q) <= 2 * k:
        return math.inf
    a, b, c = q[: -2 * k], q[k:-k], q[2 * k:]
    ab, bc, ca = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1))
    cross = np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    ok = cross > 1e-12
    return float((ab * bc * ca)[ok].min() / (2 * cross[ok]).min()) if ok.any() else math.inf


def _via_chain(net, conn):
    """Internal lanes of a connection, in driving order (split internal lanes included)."""
    chain, via = [], conn.getViaLaneID()
    while via:
        lane = net.getLane(via)
        chain.append(lane)
        out = lane.getOutgoing()
        via = out[0].getViaLaneID() if out else ""
    return chain


def _connection(net, from_edge, to_edge, lane):
    for c in net.getLane(f"{from_edge}_{lane}").getOutgoing():
        if c.getToLane().getEdge().getID() == to_edge and c.getToLane().getIndex() == lane:
            return c
    return None


def _route_lap(net, route, lane):
    """(SUMO length, geometric length) of one closed lap of ``route`` on lane index ``lane``."""
    length = geo = 0.0
    for i, e in enumerate(route):
        nxt = route[(i + 1) % len(route)]
        ln = net.getLane(f"{e}_{lane}")
        conn = _connection(net, e, nxt, lane)
        assert conn is not None, f"{e}_{lane} -> {nxt}_{lane} not connected"
        length += ln.getLength()
        geo += _shape_len(ln.getShape())
        for v in _via_chain(net, conn):
            length += v.getLength()
            geo += _shape_len(v.getShape())
    return length, geo


@pytest.fixture(scope="module")
def built():
    return {n: _read(nets.net_path(n)) for n in nets.builtin_names()}


def test_builtin_names_and_routes():
    assert nets.builtin_names() == ["crossroad", "highway", "oval"]
    assert nets.named_routes("highway")["loop"] == ["south", "east", "north", "west"]
    assert nets.options_scale("highway") == 7.0 and nets.options_scale("oval") == 1.0
    assert nets.named_routes("oval")["loop"] == ["south", "east", "north", "west"]
    assert set(nets.named_routes("crossroad")) >= {"test", "loop"}
    assert nets.netconvert_binary().is_file()
    assert nets.NETS_DIR.name == "sumo_nets"


def test_fresh_build_is_byte_identical_to_committed(tmp_path):
    fresh = nets.build(out_dir=tmp_path)
    assert [p.parent.name for p in fresh] == nets.builtin_names()
    for p in fresh:
        committed = nets.net_path(p.parent.name)
        assert p.read_bytes() == committed.read_bytes(), f"{p.parent.name}: run `tprl nets build` and commit"
    again = nets.build(out_dir=tmp_path / "again")
    assert [p.read_bytes() for p in again] == [p.read_bytes() for p in fresh]
    head = fresh[0].read_text().splitlines()[:6]
    assert not any("generated on" in line for line in head)  # date stripped
    assert str(tmp_path) not in fresh[0].read_text()  # no absolute paths


def test_diff_against_committed_clean():
    assert nets.diff_against_committed() == []


@pytest.mark.parametrize("name", ["oval", "crossroad"])
def test_two_lanes_of_half_a_metre_everywhere(built, name):
    net = built[name]
    for e in _normal_edges(net):
        lanes = e.getLanes()
        assert len(lanes) == 2, e.getID()
        for ln in lanes:
            assert ln.getWidth() == pytest.approx(LANE_W), ln.getID()
            assert ln.allows("passenger"), ln.getID()
            assert ln.getSpeed() == pytest.approx(1.0), ln.getID()
        # lane 0 is the right one: it lies right of lane 1 w.r.t. the driving direction
        (x0, y0), (x1, y1) = lanes[0].getShape()[0][:2], lanes[1].getShape()[0][:2]
        (xa, ya), (xb, yb) = lanes[1].getShape()[0][:2], lanes[1].getShape()[1][:2]
        cross = (xb - xa) * (y0 - ya) - (yb - ya) * (x0 - xa)
        assert cross < 0, f"{e.getID()}: lane 0 not right of lane 1"
        assert math.dist((x0, y0), (x1, y1)) == pytest.approx(LANE_W, abs=0.02)


def test_oval_loop_closed_and_lap_lengths(built):
    net = built["oval"]
    route = nets.named_routes("oval")["loop"]
    centre = 2 * OVAL_STRAIGHT + 2 * math.pi * OVAL_R  # 35.708 m
    for lane, radius in ((0, OVAL_R + LANE_W / 2), (1, OVAL_R - LANE_W / 2)):
        length, geo = _route_lap(net, route, lane)
        assert geo == pytest.approx(2 * OVAL_STRAIGHT + 2 * math.pi * radius, rel=0.01)  # 37.279 / 34.137 m
        assert length == pytest.approx(centre, rel=0.01)  # SUMO lane length = centre-line length
    # junctions negligible: straight-through, lane-preserving, tiny internal lanes
    for j in net.getNodes():
        for c in j.getConnections():
            assert c.getDirection() == "s" and c.getFromLane().getIndex() == c.getToLane().getIndex()
            assert sum(v.getLength() for v in _via_chain(net, c)) < 0.5


def test_crossroad_test_route(built):
    net = built["crossroad"]
    route = nets.named_routes("crossroad")["test"]
    assert len(route) >= 9
    dirs_at_c = set()
    for lane in (0, 1):
        for i, e in enumerate(route):
            nxt = route[(i + 1) % len(route)]  # includes last -> first: the lap is closed
            conn = _connection(net, e, nxt, lane)
            assert conn is not None, f"{e}_{lane} -> {nxt}_{lane}"
            if net.getEdge(e).getToNode().getID() == "C":
                dirs_at_c.add(conn.getDirection())
    assert {"s", "l", "r"} <= dirs_at_c
    length, geo = _route_lap(net, route, 0)
    assert 70 < geo < 90
    ring = nets.named_routes("crossroad")["loop"]
    assert sorted(ring) == ["ring_ES", "ring_NE", "ring_SW", "ring_WN"]
    _route_lap(net, ring, 0)


def test_crossroad_connections_lane_preserving_no_turnarounds(built):
    net = built["crossroad"]
    for e in _normal_edges(net):
        for ln in e.getLanes():
            for c in ln.getOutgoing():
                assert c.getToLane().getIndex() == ln.getIndex()
                assert c.getDirection() in ("s", "l", "r"), (ln.getID(), c.getDirection())
    # from every arm: straight, left and right at C, on both lanes
    for x in "NESW":
        for lane in (0, 1):
            dirs = {c.getDirection() for c in net.getLane(f"{x}_in_{lane}").getOutgoing()}
            assert dirs == {"s", "l", "r"}


@pytest.mark.parametrize("name", ["oval", "crossroad"])
def test_internal_lanes_drivable_and_continuous(built, name):
    net = built[name]
    for e in _normal_edges(net):
        for ln in e.getLanes():
            for c in ln.getOutgoing():
                chain = [ln] + _via_chain(net, c) + [c.getToLane()]
                inner = [p for v in chain[1:-1] for p in v.getShape()]
                assert _min_radius(inner) >= MIN_TURN_RADIUS, (ln.getID(), c.getToLane().getID())
                for a, b in zip(chain, chain[1:]):
                    sa, sb = a.getShape(), b.getShape()
                    assert math.dist(sa[-1], sb[0]) < 1e-3, (a.getID(), b.getID())
                    ha = math.atan2(sa[-1][1] - sa[-2][1], sa[-1][0] - sa[-2][0])
                    hb = math.atan2(sb[1][1] - sb[0][1], sb[1][0] - sb[0][0])
                    kink = abs((hb - ha + math.pi) % (2 * math.pi) - math.pi)
                    assert math.degrees(kink) < 10, (a.getID(), b.getID())


def test_scaled_build(tmp_path):
    out = nets.build(scale=7, out_dir=tmp_path)
    assert {p.parent.name for p in out} == {"oval", "crossroad", "highway"}
    for p in out:
        if p.parent.name == "highway":
            continue  # drawn at full scale already (its own test below)
        net = _read(p)
        for e in _normal_edges(net):
            for ln in e.getLanes():
                assert ln.getWidth() == pytest.approx(3.5)
                assert ln.getSpeed() == pytest.approx(7.0)
    oval = _read(tmp_path / "oval" / "oval.net.xml")
    _, geo = _route_lap(oval, nets.named_routes("oval")["loop"], 0)
    assert geo == pytest.approx(7 * (2 * OVAL_STRAIGHT + 2 * math.pi * (OVAL_R + LANE_W / 2)), rel=0.01)
    assert (tmp_path / "crossroad" / "routes.toml").is_file()


def test_errors(tmp_path):
    with pytest.raises(nets.NetBuildError, match="valid names: crossroad, highway, oval"):
        nets.net_path("nope")
    with pytest.raises(nets.NetBuildError, match="out_dir"):
        nets.build(scale=2)
    with pytest.raises(nets.NetBuildError, match="refusing"):
        nets.build(scale=2, out_dir=nets.NETS_DIR)
    with pytest.raises(nets.NetBuildError, match="scale must be > 0"):
        nets.build(scale=0, out_dir=tmp_path)


def test_netconvert_failure_reports_stderr(tmp_path):
    (tmp_path / "bad.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/></nodes>')
    (tmp_path / "bad.edg.xml").write_text('<edges><edge id="e" from="a" to="missing"/></edges>')
    with pytest.raises(nets.NetBuildError, match="(?s)netconvert failed for net 'bad'.*missing"):
        nets._run_netconvert("bad", tmp_path, 1.0)


def test_highway_three_lanes_of_3_5_m_in_a_closed_loop(built):
    net = built["highway"]
    route = nets.named_routes("highway")["loop"]
    for e in _normal_edges(net):
        lanes = e.getLanes()
        assert len(lanes) == 3, e.getID()
        for ln in lanes:
            assert ln.getWidth() == pytest.approx(3.5) and ln.allows("passenger")
            assert ln.getSpeed() == pytest.approx(36.0)
    for a, b in zip(route, route[1:] + route[:1]):
        assert net.getEdge(b) in net.getEdge(a).getOutgoing(), (a, b)
    _, geo = _route_lap(net, route, 0)
    assert geo == pytest.approx(2 * 400.0 + 2 * math.pi * (150.0 + 3.5), rel=0.01)  # lane 0 = outer
