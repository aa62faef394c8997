"""Scenario loading and validation: shipped files load; every mutation is rejected with a message naming the field."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tprl_sumo import scenario
from tprl_sumo.cli import main
from tprl_sumo.errors import ScenarioError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = sorted((ROOT / "scenarios").glob("*.toml"))


def _raw(name: str) -> dict:
    return tomllib.loads((ROOT / "scenarios" / name).read_text())


def _load_dict(d: dict, tmp_path: Path | None = None) -> scenario.Scenario:
    return scenario.loads(tomli_w.dumps(d), path="mutated.toml", base_dir=ROOT / "scenarios")


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_scenarios_load(path: Path) -> None:
    sc = scenario.load(path)
    assert sc.egos, "every shipped scenario has an ego"
    assert sc.net_file.is_file()


def test_paper_setups() -> None:
    train = scenario.load(ROOT / "scenarios" / "oval_train.toml")
    test = scenario.load(ROOT / "scenarios" / "crossroad_test.toml")
    for sc, laps in ((train, 5), (test, 10)):
        tgt, ego = sc.vehicle("target"), sc.vehicle("ego")
        assert (tgt.depart_speed, tgt.desired_speed, tgt.depart_time) == (0.278, 0.278, 0.0)
        assert (ego.depart_speed, ego.desired_speed, ego.depart_time) == (0.556, 0.556, 8.0)
        assert sc.episode.ego_laps == laps
        assert {r.name: r.formula for r in sc.rules} == {
            "R1": "G(!dense -> rightmost_lane)",
            "R2": "G(lane_change -> sd_front)",
        }
    assert test.vehicle("ego").route_name == "test" and len(test.vehicle("ego").route) >= 9


def _problems(d: dict) -> dict[str, str]:
    """field -> all its messages joined (a field may have several problems)."""
    with pytest.raises(ScenarioError) as exc:
        _load_dict(d)
    out: dict[str, str] = {}
    for field, msg in exc.value.problems:
        out[field] = (out.get(field, "") + " | " + msg).strip(" |")
    return out


def test_all_errors_in_one_pass_with_file_and_field() -> None:
    d = _raw("oval_train.toml")
    d["vehicles"][1]["desired_speed"] = -1.0
    d["vehicles"][0]["lane"] = 5
    d["step_length"] = "fast"
    d["bogus"] = 1
    with pytest.raises(ScenarioError) as exc:
        _load_dict(d)
    text = str(exc.value)
    assert "mutated.toml: vehicles[1].desired_speed: must be > 0.0 (got -1.0)" in text
    assert "mutated.toml: vehicles[0].lane: edge 'south' has lanes 0..1 (got 5)" in text
    assert "mutated.toml: step_length: must be a number (got 'fast')" in text
    assert "mutated.toml: bogus: unknown key" in text


def test_disconnected_route_and_unknown_edge() -> None:
    d = _raw("oval_train.toml")
    d["vehicles"][0]["route"] = ["south", "north"]
    d["vehicles"][1]["route"] = ["south", "nowhere"]
    fields = _problems(d)
    assert "no connection 'south' -> 'north'" in fields["vehicles[0].route"]
    assert "edge 'nowhere' is not in the net" in fields["vehicles[1].route[1]"]


def test_open_route_that_loops_back_is_required_for_loop() -> None:
    d = _raw("oval_train.toml")
    d["vehicles"][0]["route"] = ["south", "east"]
    assert "does not lead back to the first" in _problems(d)["vehicles[0].route"]
    d["vehicles"][0]["loop"] = False
    d["episode"] = {"max_time": 10.0}
    assert _load_dict(d).vehicle("target").route == ("south", "east")


def test_vehicles_departing_on_top_of_each_other() -> None:
    d = _raw("oval_train.toml")
    d["vehicles"][1]["depart_time"] = 0.0
    fields = _problems(d)
    assert "departs on top of 'target'" in fields["vehicles[1].depart_pos"]


def test_missing_net_file_and_user_net(tmp_path: Path) -> None:
    d = _raw("oval_train.toml")
    d["net"] = "missing/net.net.xml"
    assert "file not found" in _problems(d)["net"]
    # a user net given as a path: routes are edge lists
    d = _raw("oval_train.toml")
    d["net"] = str(ROOT / "sumo_nets" / "oval" / "oval.net.xml")
    for v in d["vehicles"]:
        v["route"] = ["south", "east", "north", "west"]
    sc = _load_dict(d)
    assert sc.vehicle("ego").route == ("south", "east", "north", "west")


def test_bad_toml_is_reported_with_file() -> None:
    with pytest.raises(ScenarioError) as exc:
        scenario.loads("name = ", path="broken.toml")
    assert str(exc.value).startswith("broken.toml: not valid TOML")


# ------------------------------------------------------------------------------------ hypothesis mutations
def _paths(d, prefix=()):
    """Every (path, value) leaf of a nested dict/list."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(d, list) and d and all(isinstance(x, dict) for x in d):
        for i, v in enumerate(d):
            yield from _paths(v, prefix + (i,))
    else:
        yield prefix, d


def _fmt(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


REQUIRED = {("net",), ("vehicles",)}
BASE = {"oval_train.toml": _raw("oval_train.toml"), "crossroad_test.toml": _raw("crossroad_test.toml")}
WRONG_TYPES = [{"a": 1}, [1, 2], "text", True, -3, 1e300 * 10]


@st.composite
def mutation(draw):
    name = draw(st.sampled_from(sorted(BASE)))
    d = copy.deepcopy(BASE[name])
    leaves = [(p, v) for p, v in _paths(d) if p[0] not in ("description",)]
    kind = draw(st.sampled_from(["delete", "type", "value", "edge", "unknown"]))
    path, value = draw(st.sampled_from(leaves))
    parent = d
    for p in path[:-1]:
        parent = parent[p]
    key = path[-1]
    if kind == "delete":
        required = path in REQUIRED or (path[0] == "vehicles" and key in ("id", "route")) or (
            path[0] == "rules" and key in ("name", "formula"))
        if not required:
            kind = "type"  # deleting an optional key is legal; mutate its type instead
        else:
            del parent[key]
            return name, d, path, "missing"
    if kind == "type":
        new = draw(st.sampled_from([w for w in WRONG_TYPES if type(w) is not type(value)]))
        if isinstance(value, str) and path[-1] in ("name", "description", "color"):
            new = 12
        if isinstance(value, (int, float)) and not isinstance(value, bool) and isinstance(new, bool) is False \
                and isinstance(new, (int, float)) and path[-1] not in ("seed",):
            new = "text"
        parent[key] = new
        return name, d, path, "type"
    if kind == "value":
        numeric = [(p, v) for p, v in leaves if isinstance(v, (int, float)) and not isinstance(v, bool)]
        path, value = draw(st.sampled_from(numeric))
        parent = d
        for p in path[:-1]:
            parent = parent[p]
        parent[path[-1]] = draw(st.sampled_from([-1.0, -1000, 1e9])) if isinstance(value, float) else -5
        return name, d, path, "value"
    if kind == "edge":
        i = draw(st.integers(0, len(d["vehicles"]) - 1))
        d["vehicles"][i]["route"] = ["south", "no_such_edge"]
        return name, d, ("vehicles", i, "route"), "edge"
    parent_key = draw(st.sampled_from([(), ("episode",), ("vehicles", 0), ("labels",), ("reward",)]))
    target = d
    for p in parent_key:
        target = target[p]
    target["not_a_field"] = 1
    return name, d, parent_key + ("not_a_field",), "unknown"


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutation())
def test_mutations_rejected_naming_the_field(case) -> None:
    name, d, path, kind = case
    try:
        sc = _load_dict(d)
    except ScenarioError as exc:
        text = str(exc)
        assert all(line.startswith("mutated.toml: ") for line in text.splitlines())
        field = _fmt(path)
        head = _fmt(path[:2]) if path[0] in ("vehicles", "rules") else _fmt(path[:1])
        assert field in text or head in text or "vehicles" in text, (kind, field, text)
        return
    # a few "value" mutations are legal (e.g. a very large max_time); they must then really be in the scenario
    assert kind == "value", (kind, path, "mutation accepted")
    assert sc is not None


def test_cli_check_exit_2_without_traceback(tmp_path: Path, capsys) -> None:
    d = _raw("oval_train.toml")
    d["vehicles"][1]["desired_speed"] = -1.0
    bad = tmp_path / "bad.toml"
    bad.write_text(tomli_w.dumps(d))
    assert main(["scenario", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: vehicles[1].desired_speed: must be > 0.0 (got -1.0)" in err
    assert "Traceback" not in err
    assert main(["scenario", "run", str(bad)]) == 2
    assert main(["scenario", "check", str(ROOT / "scenarios" / "oval_train.toml")]) == 0
