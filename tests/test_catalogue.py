"""The rule catalogue: its entries, scenarios that `use` them, the CLI, and the rule book on real SUMO runs."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import tomli_w

from tprl_sumo import scenario
from tprl_sumo.catalogue import CatalogueError, catalogue, catalogue_rule
from tprl_sumo.cli import main
from tprl_sumo.errors import ScenarioError
from tprl_sumo.ltl import KNOWN_ATOMS, monitorability_problem, truth_values
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.rules.monitor import PAPER_RULES
from tprl_sumo.rules.reward import RuleBook
from tprl_sumo.sim.world import World

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
OVAL = scenario.load("oval_train")


def test_every_entry_is_a_monitorable_rule_with_a_source() -> None:
    rules = catalogue()
    assert len(rules) >= 6
    for rid, r in rules.items():
        f = r.formula()
        assert monitorability_problem(f) is None, rid
        assert set(r.labels) <= KNOWN_ATOMS and r.source and r.summary and r.scale > 0
        assert set(r.parameter_docs) == set(r.parameters), rid
    assert {rid: str(rules[rid].formula()) for rid in ("R1", "R2")} == PAPER_RULES


def test_parameters_fill_the_formula() -> None:
    r = catalogue_rule("keep_right_grace")
    assert str(r.formula()) == "G(O[0,3] dense | rightmost_lane)"
    assert str(r.formula({"grace": 0.5})) == "G(O[0,0.5] dense | rightmost_lane)"
    with pytest.raises(CatalogueError, match="unknown parameter"):
        r.formula({"graze": 1.0})
    with pytest.raises(CatalogueError, match=">= 0"):
        r.formula({"grace": -1.0})
    with pytest.raises(CatalogueError, match="unknown rule id 'keep_rite'"):
        catalogue_rule("keep_rite")


def _scenario_with(rules: list[dict], tmp_path: Path) -> Path:
    raw = tomllib.loads((ROOT / "scenarios" / "oval_train.toml").read_text())
    raw["rules"] = rules
    path = tmp_path / "rules.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def test_scenarios_use_catalogue_rules_and_write_their_own(tmp_path: Path) -> None:
    path = _scenario_with(
        [{"use": "keep_right_grace", "params": {"grace": 1.5}, "weight": 2.0},
         {"use": "R2"},
         {"name": "mine", "formula": "G(lane_change -> F[0,2] rightmost_lane)"}],
        tmp_path,
    )
    sc = scenario.load(path)
    assert [(r.name, r.formula, r.weight, r.use) for r in sc.rules] == [
        ("keep_right_grace", "G(O[0,1.5] dense | rightmost_lane)", 2.0, "keep_right_grace"),
        ("R2", "G(lane_change -> sd_front)", 1.0, "R2"),
        ("mine", "G(lane_change -> F[0,2] rightmost_lane)", 1.0, ""),
    ]
    assert sc.rules[0].scale == catalogue_rule("keep_right_grace").scale and sc.rules[2].scale == 1.0


@pytest.mark.parametrize(
    ("rule", "field", "fragment"),
    [
        ({"use": "keep_rite"}, "rules[0].use", "unknown rule id 'keep_rite'"),
        ({"use": "keep_right_grace", "params": {"graze": 1.0}}, "rules[0].params.graze", "unknown parameter"),
        ({"name": "x", "formula": "G(O[5,1] dense)"}, "rules[0].formula", "need a <= b"),
        ({"name": "x", "formula": "G(dense -> F(O[0,1] rightmost_lane))"}, "rules[0].formula", "mixes"),
        ({"use": "R1", "formula": "G dense"}, "rules[0].formula", "takes its formula"),
    ],
)
def test_rule_errors_name_file_and_field_and_exit_2(tmp_path: Path, capsys, rule, field, fragment) -> None:
    path = _scenario_with([rule], tmp_path)
    with pytest.raises(ScenarioError) as info:
        scenario.load(path)
    lines = info.value.lines()
    assert any(line.startswith(f"{path}: {field}: ") and fragment in line for line in lines), lines
    assert main(["scenario", "check", str(path)]) == 2
    assert f"{path}: {field}: " in capsys.readouterr().err


def test_cli_rules_list_and_explain(capsys) -> None:
    assert main(["rules", "list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert list(listed) == list(catalogue())
    assert main(["rules", "explain", "return_right", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["formula"] == "G(!rightmost_lane & !dense -> F[0,4](rightmost_lane | dense))"
    assert info["labels"] == ["dense", "rightmost_lane"] and info["delay_steps"] == 200
    assert info["parameters"]["within"]["value"] == 4.0 and "StVO" in info["source"]
    assert main(["rules", "explain", "keep_right_grace"]) == 0
    assert "grace = 3" in capsys.readouterr().out
    assert main(["rules", "explain", "nope"]) == 2
    assert "unknown rule id 'nope'" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------- SUMO runs


def _drive(sc, steps: int, robustness: bool = False):
    """The rule policy drives every ego; per step and ego the StepRewards; the book after finish()."""
    book = RuleBook.from_scenario(sc, robustness=robustness)
    drivers = {v.id: PlannerDriver(policy=RulePolicy()) for v in sc.egos}
    rows: dict[str, list] = {e: [] for e in book.egos}
    with World(sc, drivers) as world:
        world.reset(sc.seed)
        book.reset()
        for _ in range(steps):
            world.step()
            for ego, r in book.step(world).items():
                rows[ego].append(r)
    extra = book.finish()
    return book, rows, extra


def test_catalogue_r1_r2_equal_the_written_paper_rules() -> None:
    """`use = "R1"` and `use = "R2"` give bit-identical rewards and verdicts to the written rules."""
    used = replace(OVAL, rules=tuple(replace(r, use=r.name) for r in OVAL.rules))
    written_book, written, _ = _drive(OVAL, 1500)
    used_book, used_rows, _ = _drive(used, 1500)
    assert [(r.total, r.per_rule, r.violated) for r in written["ego"]] == [
        (r.total, r.per_rule, r.violated) for r in used_rows["ego"]
    ]
    assert written_book.compliance() == used_book.compliance()


@pytest.fixture(scope="module")
def catalogue_run():
    sc = scenario.load("oval_catalogue")
    both = replace(sc, vehicles=tuple(replace(v, role="ego") for v in sc.vehicles))  # two egos
    return both, _drive(both, 2500)


def test_every_catalogue_rule_online_equals_offline_on_sumo(catalogue_run) -> None:
    """Each rule's counted violations are exactly the positions where its body is false on the recorded labels."""
    sc, (book, rows, _) = catalogue_run
    assert len(sc.rules) == len(catalogue()) and book.egos == ("target", "ego")
    for ego in book.egos:
        trace = [r.labels for r in rows[ego]]
        for m in book.monitors[ego]:
            body = m.formula.arg  # every catalogue rule is G(body)
            truth = truth_values(body, trace, step_length=sc.step_length)
            assert m.violation_steps == [i for i, ok in enumerate(truth) if not ok], (ego, m.name)


def test_robustness_preset_rewards(catalogue_run) -> None:
    sc, (book, rows, extra) = catalogue_run
    assert sc.reward.preset == "robustness"
    scales = {r.name: (r.weight, r.scale) for r in sc.rules}
    seen_negative = set()
    for ego in book.egos:
        for r in rows[ego]:
            assert set(r.robustness) == set(scales)
            # clipped like the labels: the infinities of empty windows (lane_change_spacing's !Y at the first
            # step) become +-relation_range
            assert all(math.isnan(v) or abs(v) <= sc.labels.relation_range for v in r.robustness.values())
            for name, term in r.per_rule.items():
                rho = r.robustness[name]
                weight, scale = scales[name]
                if math.isnan(rho):  # the first `delay` steps of return_right
                    assert name == "return_right" and term == 0.0
                    continue
                assert term == pytest.approx(weight * max(-1.0, min(1.0, rho / scale)))
                assert -weight <= term <= weight
                if rho < 0:
                    assert name in r.violated  # robustness and the verdict agree in sign
                    seen_negative.add(name)
                elif rho > 0:
                    assert name not in r.violated
            assert r.total == pytest.approx(sum(r.per_rule.values()) + r.progress)
    assert "R1" in seen_negative or "keep_right_grace" in seen_negative or "safe_distance" in seen_negative
    assert set(extra) == set(book.egos)
