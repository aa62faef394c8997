"""Authoring tools: `tprl scenario new` on built-in and user nets (built here by netconvert from plain XML),
`tprl scenario list`, `tprl scenario show`, and the validation of nets, widths and drivable routes."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tprl_sumo import nets, scenario
from tprl_sumo.authoring.show import scale_bar_length
from tprl_sumo.cli import main
from tprl_sumo.errors import ScenarioError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent


def build_net(tmp: Path, name: str, nodes: dict[str, tuple[float, float]], edges: list[tuple], lanes: int = 3,
              width: float = 3.5, speed: float = 20.0) -> Path:
    """A .net.xml built by netconvert: `edges` = (id, from, to[, allow]); every edge `lanes` x `width` [m]."""
    nod = "".join(f'<node id="{n}" x="{x}" y="{y}"/>' for n, (x, y) in nodes.items())
    edg = "".join(f'<edge id="{e[0]}" from="{e[1]}" to="{e[2]}" numLanes="{lanes}" width="{width}" '
                  f'speed="{speed}"{f" allow={chr(34)}{e[3]}{chr(34)}" if len(e) > 3 else ""}/>' for e in edges)
    (tmp / f"{name}.nod.xml").write_text(f"<nodes>{nod}</nodes>")
    (tmp / f"{name}.edg.xml").write_text(f"<edges>{edg}</edges>")
    out = tmp / f"{name}.net.xml"
    subprocess.run([str(nets.netconvert_binary()), "-n", f"{name}.nod.xml", "-e", f"{name}.edg.xml", "-o", out.name,
                    "--no-turnarounds", "true", "--offset.disable-normalization", "true", "--no-warnings", "true"],
                   cwd=tmp, check=True, capture_output=True)
    return out


RECT = {"A": (0, 0), "B": (200, 0), "C": (200, 100), "D": (0, 100)}
RECT_LOOP = [("AB", "A", "B"), ("BC", "B", "C"), ("CD", "C", "D"), ("DA", "D", "A")]


@pytest.fixture(scope="module")
def full_net(tmp_path_factory) -> Path:
    """A full-scale loop: a 200 x 100 m rectangle, 3 lanes of 3.5 m, 20 m/s."""
    return build_net(tmp_path_factory.mktemp("full"), "rect", RECT, RECT_LOOP)


def _fields(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if re.match(r"^\w+ = ", ln)]


def test_new_on_a_full_scale_user_net(full_net: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "sub" / "mine.toml"
    out.parent.mkdir()
    assert main(["scenario", "new", "--net", str(full_net), "--out", str(out), "--egos", "2", "--targets", "3"]) == 0
    assert main(["scenario", "check", str(out)]) == 0
    sc = scenario.load(out)
    assert len(sc.egos) == 2 and len(sc.targets) == 3
    assert sc.net_file == full_net.resolve()
    assert not Path(tomllib.loads(out.read_text())["net"]).is_absolute()  # relative to the scenario file
    v = sc.vehicles[0]
    assert v.loop and sorted(v.route) == ["AB", "BC", "CD", "DA"]
    k = 3.5 / 0.5  # the model cars x 7 on 3.5 m lanes
    assert (v.length, v.width, v.wheelbase, v.min_gap) == pytest.approx((0.5 * k, 0.25 * k, 0.33 * k, 0.1 * k))
    assert v.desired_speed == pytest.approx(0.278 * 20) and sc.egos[0].desired_speed == pytest.approx(0.556 * 20)
    assert v.max_decel == 4.5 and v.emergency_decel == 9.0  # capped at passenger-car values
    assert sc.labels.relation_range == pytest.approx(5.0 * k) and sc.labels.other_decel == 9.0
    assert {t.lane for t in sc.targets} == {0, 1, 2}  # spread across the lanes
    assert sc.randomize.active and sc.randomize.lanes == (0, 1, 2) and sc.randomize.targets == (1, 3)
    assert all("#" in ln for ln in _fields(out)), [ln for ln in _fields(out) if "#" not in ln]
    assert "written" in capsys.readouterr().out
    # never overwritten
    assert main(["scenario", "new", "--net", str(full_net), "--out", str(out)]) == 2


@pytest.mark.parametrize("net, edges", [("oval", 4), ("crossroad", 12)])
def test_new_on_built_in_nets_finds_the_longest_loop(net: str, edges: int, tmp_path: Path) -> None:
    out = tmp_path / f"{net}.toml"
    assert main(["scenario", "new", "--net", net, "--out", str(out)]) == 0
    sc = scenario.load(out)
    assert sc.net == net and tomllib.loads(out.read_text())["net"] == net
    (ego,) = sc.egos
    assert ego.loop and len(ego.route) == edges and ego.width == 0.25 and ego.desired_speed == 0.556
    assert sc.targets[0].desired_speed == 0.278 and ego.depart_time == 8.0  # the paper's setup
    if net == "crossroad":  # the lap passes the central junction four times, as the paper's test route does
        assert sum(e in ("S_in", "N_in", "E_in", "W_in") for e in ego.route) == 4


def test_new_without_a_loop_drives_the_longest_trip(tmp_path: Path) -> None:
    line = build_net(tmp_path, "line", {"A": (0, 0), "B": (300, 0), "C": (600, 50)},
                     [("AB", "A", "B"), ("BC", "B", "C")], lanes=2)
    out = tmp_path / "line.toml"
    assert main(["scenario", "new", "--net", str(line), "--out", str(out)]) == 0
    sc = scenario.load(out)
    assert sc.egos[0].route == ("AB", "BC") and not sc.egos[0].loop
    assert sc.episode.ego_laps is None and sc.episode.max_time is not None


def test_new_refuses_a_net_without_drivable_lanes(tmp_path: Path, capsys) -> None:
    bus = build_net(tmp_path, "bus", RECT, [(*e, "bus") for e in RECT_LOOP])
    out = tmp_path / "bus.toml"
    assert main(["scenario", "new", "--net", str(bus), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out}: net: " in err and "no edge with a lane open to vClass 'passenger'" in err
    assert not out.exists()
    assert main(["scenario", "new", "--net", str(tmp_path / "none.net.xml"), "--out", str(out)]) == 2
    assert main(["scenario", "new", "--net", "ring", "--out", str(out)]) == 2
    assert "must be a built-in net" in capsys.readouterr().err and not out.exists()


# ------------------------------------------------------------------------------------------- validation
def _check(text: str, path: Path) -> list[str]:
    path.write_text(text)
    with pytest.raises(ScenarioError) as exc:
        scenario.load(path)
    return exc.value.lines()


def _scenario_text(net: str, vehicles: list[dict], routes: dict | None = None) -> str:
    lines = [f'net = "{net}"', "[episode]", "max_time = 60.0"]
    if routes:
        lines.append("[routes]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in routes.items()]
    for v in vehicles:
        lines.append("[[vehicles]]")
        lines += [f"{k} = {json.dumps(x)}" for k, x in v.items()]
    return "\n".join(lines) + "\n"


def test_net_narrower_than_every_vehicle(tmp_path: Path, capsys) -> None:
    net = build_net(tmp_path, "narrow", RECT, RECT_LOOP, lanes=2, width=0.2, speed=1.0)  # model cars are 0.25 m
    f = tmp_path / "narrow.toml"
    text = _scenario_text(net.name, [{"id": "ego", "role": "ego", "route": ["AB", "BC", "CD", "DA"]}])
    lines = _check(text, f)
    assert lines == [f"{f}: net: its lanes are narrower than every vehicle: widest lane 0.2 m, narrowest vehicle "
                     f"0.25 m (a net at another scale? `tprl nets build --scale K` builds the built-in nets at "
                     f"another size)"]
    assert main(["scenario", "check", str(f)]) == 2
    assert "its lanes are narrower" in capsys.readouterr().err


def test_vehicle_wider_than_its_lane(tmp_path: Path) -> None:
    f = tmp_path / "wide.toml"
    text = _scenario_text("oval", [{"id": "t", "route": "loop", "depart_speed": 0.278},
                                   {"id": "ego", "role": "ego", "route": "loop", "depart_time": 8.0, "width": 0.6}])
    (line,) = _check(text, f)
    assert line.startswith(f"{f}: vehicles[1].width: wider than lane ") and "(0.5 m;" in line
    assert line.endswith("(got 0.6)")


def test_route_closed_to_the_vehicle_class(tmp_path: Path) -> None:
    # a rectangle whose north side is a bus lane only: the loop is connected but not drivable by a car
    net = build_net(tmp_path, "busway", RECT, [*RECT_LOOP[:2], ("CD", "C", "D", "bus"), RECT_LOOP[3]])
    f = tmp_path / "busway.toml"
    text = _scenario_text(net.name, [{"id": "ego", "role": "ego", "route": ["AB", "BC", "CD", "DA"],
                                      "length": 4.5, "width": 1.8, "wheelbase": 2.7}])
    lines = _check(text, f)
    assert f"{f}: vehicles[0].route[2]: edge 'CD' has no lane open to vClass 'passenger'" in lines[0]
    assert "allow: bus" in lines[0]
    # the open part of it is fine; a loop whose last edge does not lead to its first is not
    lines = _check(_scenario_text(net.name, [{"id": "ego", "role": "ego", "route": ["AB", "BC"], "width": 1.8,
                                              "length": 4.5, "wheelbase": 2.7}]), f)
    assert lines == [f"{f}: vehicles[0].route: the last edge does not lead back to the first (loop = true): no "
                     f"connection 'BC' -> 'AB'"]
    f.write_text(_scenario_text(net.name, [{"id": "ego", "role": "ego", "route": ["AB", "BC"], "loop": False,
                                            "width": 1.8, "length": 4.5, "wheelbase": 2.7}]))
    assert scenario.load(f).egos[0].route == ("AB", "BC")


def test_depart_lane_closed_to_the_vehicle_class(tmp_path: Path) -> None:
    nod = "".join(f'<node id="{n}" x="{x}" y="{y}"/>' for n, (x, y) in RECT.items())
    edg = ('<edge id="AB" from="A" to="B" numLanes="2" width="3.5" speed="20">'
           '<lane index="0" allow="bus"/></edge>'
           + "".join(f'<edge id="{e}" from="{a}" to="{b}" numLanes="2" width="3.5" speed="20"/>'
                     for e, a, b in RECT_LOOP[1:]))
    (tmp_path / "bl.nod.xml").write_text(f"<nodes>{nod}</nodes>")
    (tmp_path / "bl.edg.xml").write_text(f"<edges>{edg}</edges>")
    subprocess.run([str(nets.netconvert_binary()), "-n", "bl.nod.xml", "-e", "bl.edg.xml", "-o", "bl.net.xml",
                    "--no-turnarounds", "true", "--no-warnings", "true"], cwd=tmp_path, check=True,
                   capture_output=True)
    f = tmp_path / "bl.toml"
    car = {"length": 4.5, "width": 1.8, "wheelbase": 2.7}
    lines = _check(_scenario_text("bl.net.xml", [{"id": "ego", "role": "ego", "route": ["AB", "BC", "CD", "DA"],
                                                  "lane": 0, **car}]), f)
    assert lines == [f"{f}: vehicles[0].lane: lane 0 of edge 'AB' is closed to vClass 'passenger' (got 0)"]
    f.write_text(_scenario_text("bl.net.xml", [{"id": "ego", "role": "ego", "route": ["AB", "BC", "CD", "DA"],
                                                "lane": 1, **car}]))
    assert scenario.load(f).egos[0].lane == 1


def test_shipped_scenarios_still_pass() -> None:
    assert main(["scenario", "check", *scenario.builtin_names()]) == 0


# ------------------------------------------------------------------------------------------- list, show
def test_list_names_every_built_in_scenario_and_net(capsys) -> None:
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    for name in scenario.builtin_names() + nets.builtin_names():
        assert re.search(rf"^\s+{name}\s", out, re.M), name
    assert main(["scenario", "list", "--json"]) == 0
    cat = json.loads(capsys.readouterr().out)
    assert [s["name"] for s in cat["scenarios"]] == scenario.builtin_names()
    oval = next(n for n in cat["nets"] if n["name"] == "oval")
    assert oval["lane_width_m"] == [0.5] and oval["routes"] == ["loop"] and oval["lanes_per_edge"] == [2]


@pytest.mark.parametrize("extent, bar", [(10.0, 2.0), (15.0, 2.0), (34.6, 5.0), (200.0, 20.0), (0.9, 0.1)])
def test_scale_bar_is_a_round_fifth(extent: float, bar: float) -> None:
    assert scale_bar_length(extent) == pytest.approx(bar)


def test_show_draws_a_png(full_net: Path, tmp_path: Path, capsys) -> None:
    import matplotlib.image as mpimg

    for src in ("crossroad_test", "new"):
        if src == "new":
            f = tmp_path / "full.toml"
            assert main(["scenario", "new", "--net", str(full_net), "--out", str(f), "--targets", "2"]) == 0
            src = str(f)
        png = tmp_path / f"{Path(src).stem}.png"
        assert main(["scenario", "show", src, "--png", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(png)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert (img[..., :3].std(axis=(0, 1)) > 0.05).all()  # not blank
    assert main(["scenario", "show", "oval_train", "--png", str(tmp_path / "x.jpg")]) == 2
    assert main(["scenario", "show", "no_such", "--png", str(tmp_path / "y.png")]) == 2
    assert not (tmp_path / "x.jpg").exists() and not (tmp_path / "y.png").exists()
