"""Online monitor (tprl_sumo.rules.monitor) checked against the offline LTLf semantics (holds).

What is checkable, and checked, at every step k of a random trace (r = start of the current segment):
* VIOLATED  -> holds(rule, trace[r:k+1] + e) is False for e = no extension, every one-step extension and random
  longer ones (the verdict claims this for *every* extension);
* SATISFIED -> the same with True;
* any verdict -> finish() at this point (on a copy) equals holds(rule, trace[r:k+1]);
* the segment restarts at k+1 exactly after a decided verdict.
Monitors are sound, not necessarily anticipatory for arbitrary formulas, so an UNDECIDED verdict is not checked
against all extensions; for the rule shapes below where the earliest verdict is known, it is checked exactly.
"""

from __future__ import annotations

import copy
import itertools
import math
import pickle
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tprl_sumo.bench.rules import bench_monitors
from tprl_sumo.rules import (
    KNOWN_ATOMS,
    PAPER_RULES,
    FormulaError,
    MissingAtomError,
    RuleMonitor,
    Verdict,
    holds,
    parse,
)

V, S, U = Verdict.VIOLATED, Verdict.SATISFIED, Verdict.UNDECIDED
ATOMS = ("a", "b", "c")
LABELINGS = [dict(zip(ATOMS, bits)) for bits in itertools.product([False, True], repeat=len(ATOMS))]

_spell = {"not": "!", "X": "X", "G": "G", "F": "F", "and": "&", "or": "|", "implies": "->", "iff": "<->", "U": "U"}
tuple_formulas = st.recursive(
    st.sampled_from([("atom", x) for x in ATOMS] + [("true",), ("false",)]),
    lambda kids: st.one_of(
        st.tuples(st.sampled_from(["not", "X", "G", "F"]), kids),
        st.tuples(st.sampled_from(["and", "or", "implies", "iff", "U"]), kids, kids),
    ),
    max_leaves=8,
)
prop_formulas = st.recursive(
    st.sampled_from([("atom", x) for x in ATOMS] + [("true",), ("false",)]),
    lambda kids: st.one_of(
        st.tuples(st.just("not"), kids), st.tuples(st.sampled_from(["and", "or", "implies", "iff"]), kids, kids)
    ),
    max_leaves=6,
)
traces = st.lists(st.sampled_from(LABELINGS), min_size=1, max_size=10)


def text_of(f: tuple) -> str:
    if f[0] == "atom":
        return f[1]
    if f[0] in ("true", "false"):
        return f[0]
    if len(f) == 2:
        return f"{_spell[f[0]]}({text_of(f[1])})"
    return f"({text_of(f[1])}) {_spell[f[0]]} ({text_of(f[2])})"


def check_run(text: str, trace: list[dict[str, bool]], rnd: random.Random, fast_path: bool = True) -> list[Verdict]:
    """Step a monitor over ``trace`` and check every verdict against holds(); returns the verdicts."""
    formula = parse(text)
    m = RuleMonitor(formula, fast_path=fast_path)
    start, verdicts = 0, []
    for k, labels in enumerate(trace):
        verdict = m.step(labels)
        verdicts.append(verdict)
        segment = trace[start : k + 1]
        probe = copy.copy(m)
        assert probe.finish() is (S if holds(formula, segment) else V), (text, segment)
        if verdict is not U:
            expected = verdict is S
            extensions = [[]] + [[x] for x in LABELINGS]
            extensions += [[rnd.choice(LABELINGS) for _ in range(rnd.randint(2, 4))] for _ in range(4)]
            for extension in extensions:
                assert holds(formula, segment + extension) is expected, (text, segment, extension, verdict)
            start = k + 1
        assert m.segment_start == start
    assert m.steps == len(trace)
    assert m.violations == verdicts.count(V) == len(m.violation_steps)
    assert m.violation_steps == [k for k, v in enumerate(verdicts) if v is V]
    assert m.holding_steps == len(trace) - verdicts.count(V)
    final = m.finish()
    assert final is (S if holds(formula, trace[start:]) else V) if start < len(trace) else final is verdicts[-1]
    return verdicts


@settings(max_examples=200, deadline=None)
@given(tuple_formulas, traces, st.randoms(use_true_random=False))
def test_progression_verdicts_agree_with_holds(f: tuple, trace: list, rnd: random.Random) -> None:
    check_run(text_of(f), trace, rnd)


@settings(max_examples=100, deadline=None)
@given(prop_formulas, traces, st.randoms(use_true_random=False))
def test_invariant_fast_path_is_exact(f: tuple, trace: list, rnd: random.Random) -> None:
    text = f"G({text_of(f)})"
    fast = check_run(text, trace, rnd, fast_path=True)
    slow = check_run(text, trace, rnd, fast_path=False)
    assert fast == slow
    assert RuleMonitor(text).uses_fast_path and not RuleMonitor(text, fast_path=False).uses_fast_path
    # A G(f) step is violated exactly when f is false at that step, and G-rules are never SATISFIED by step().
    body = parse(text_of(f))
    assert fast == [U if holds(body, [labels]) else V for labels in trace]


@pytest.mark.parametrize(
    "text",
    [
        "G(a -> X b)",
        "a U b",
        "F a",
        "X a",
        "!X true",
        "G(a -> F b)",
        "G F a",
        "F G a",
        "X X a | G b",
        "a <-> X a",
        "X a & !X a",  # contradictions and tautologies the simplifier must resolve soundly
        "F b & !F b",
        "G a | !G a",
    ],
)
def test_exhaustive_short_traces(text: str) -> None:
    rnd = random.Random(0)
    labelings = [{"a": x, "b": y, "c": False} for x in (False, True) for y in (False, True)]
    for trace in itertools.product(labelings, repeat=4):
        check_run(text, list(trace), rnd)


# ---------------------------------------------------------------------------------------------------------------
# Exact verdict sequences (the documented restart behaviour)


def _run(text: str, **columns: str) -> tuple[RuleMonitor, list[Verdict]]:
    n = len(next(iter(columns.values())))
    trace = [{name: bits[i] == "1" for name, bits in columns.items()} for i in range(n)]
    m = RuleMonitor(text)
    return m, [m.step(labels) for labels in trace]


def test_paper_rule_r1_counts_every_offending_step() -> None:
    m, verdicts = _run(PAPER_RULES["R1"], dense="00110", rightmost_lane="01000")
    assert verdicts == [V, U, U, U, V]
    assert m.uses_fast_path
    assert (m.steps, m.violations, m.holding_steps, m.violation_steps) == (5, 2, 3, [0, 4])
    assert m.compliance == pytest.approx(0.6)
    assert m.finish() is V  # the last step decided; nothing counted twice
    assert m.violations == 2 and m.finished


def test_safety_violation_detected_at_the_first_certain_step() -> None:
    _, verdicts = _run("G(a -> X b)", a="0110000", b="0001000")
    # a at 1 needs b at 2: fails at 2 -> violation at 2, restart at 3 (a at 2 is not re-examined);
    assert verdicts == [U, U, V, U, U, U, U]


def test_guarantee_rule_satisfied_then_restarts() -> None:
    m, verdicts = _run("F a", a="0100")
    assert verdicts == [U, S, U, U]
    assert m.segment_start == 2
    assert m.finish() is V  # the segment 2..3 never saw a
    assert (m.violations, m.violation_steps, m.satisfactions, m.holding_steps) == (1, [3], 1, 3)
    assert m.compliance == pytest.approx(0.75)


def test_last_step_distinction() -> None:
    m, verdicts = _run("X a", a="0")
    assert verdicts == [U] and m.finish() is V  # X is false at the last step
    m, verdicts = _run("!X true", a="00")
    assert verdicts == [U, V]  # the residual was false after step 0, but a trace ending there satisfied it
    m, verdicts = _run("!X true", a="0")
    assert m.finish() is S
    m, verdicts = _run("X true", a="00")
    assert verdicts == [U, S]


def test_until_verdicts() -> None:
    _, verdicts = _run("a U b", a="1100", b="0010")
    assert verdicts == [U, U, S, V]  # restart at 3: a and b false -> violated at once
    m, verdicts = _run("a U b", a="11", b="00")
    assert verdicts == [U, U] and m.finish() is V  # strong until


def test_documented_late_detection() -> None:
    """docs/rules.md: a contradiction between temporal subformulas is found only when it surfaces (sound, late)."""
    m = RuleMonitor("G a & F !a")
    assert [m.step({"a": True}) for _ in range(3)] == [U, U, U]
    assert str(m.residual) == "F !a & G a"
    assert m.finish() is V


def test_liveness_residuals_stay_finite() -> None:
    rnd = random.Random(1)
    for text in ("G(a -> F b)", "G(a -> X X b) & F c", "G(a U (b | X c))"):
        m = RuleMonitor(text)
        seen = set()
        for _ in range(3000):
            m.step(rnd.choice(LABELINGS))
            seen.add(m.residual)
        assert len(seen) < 20, (text, len(seen))


# ---------------------------------------------------------------------------------------------------------------
# API details


def test_missing_labels_raise_on_both_paths() -> None:
    for fast in (True, False):
        m = RuleMonitor("G(a -> b)", name="R", fast_path=fast)
        m.step({"a": True, "b": True})
        with pytest.raises(MissingAtomError) as info:
            m.step({"a": False})  # b is missing even though a short-circuit would not need it
        assert (info.value.atom, info.value.step) == ("b", 1)
        assert str(info.value) == "step 1 has no label 'b' for rule 'R' (needs a, b)"
        assert m.steps == 1  # the failed step is not counted


def test_lifecycle_errors_and_reset() -> None:
    m = RuleMonitor("G a", name="keep_a", weight=2.5)
    with pytest.raises(ValueError, match="finish\\(\\) without any step"):
        m.finish()
    assert math.isnan(m.compliance)
    m.step({"a": False})
    assert m.finish() is V and m.finish() is V
    with pytest.raises(RuntimeError, match="call reset"):
        m.step({"a": True})
    m.reset()
    assert (m.steps, m.violations, m.violation_steps, m.finished) == (0, 0, [], False)
    assert m.step({"a": True}) is U and m.finish() is S
    assert (m.name, m.weight, m.atoms) == ("keep_a", 2.5, ("a",))
    with pytest.raises(ValueError, match="finite"):
        RuleMonitor("G a", weight=float("nan"))


def test_construction_from_text_and_known_atoms() -> None:
    m = RuleMonitor(PAPER_RULES["R2"], known_atoms=KNOWN_ATOMS)
    assert m.name == "G(lane_change -> sd_front)" and m.atoms == ("lane_change", "sd_front")
    with pytest.raises(FormulaError, match="unknown atom 'lane_chnge'"):
        RuleMonitor("G(lane_chnge -> sd_front)", known_atoms=KNOWN_ATOMS)
    with pytest.raises(FormulaError, match="unknown atom 'zz'"):
        RuleMonitor(parse("G zz"), known_atoms=KNOWN_ATOMS)
    with pytest.raises(TypeError):
        RuleMonitor(42)  # type: ignore[arg-type]


@pytest.mark.parametrize("text, fast", [("G(a -> F b)", True), ("G(a | b)", True), ("G(a | b)", False)])
def test_pickle_mid_episode(text: str, fast: bool) -> None:
    rnd = random.Random(2)
    trace = [rnd.choice(LABELINGS) for _ in range(40)]
    m = RuleMonitor(text, name="r", fast_path=fast)
    for labels in trace[:20]:
        m.step(labels)
    clone = pickle.loads(pickle.dumps(m))
    assert (clone.steps, clone.violation_steps, clone.residual) == (m.steps, m.violation_steps, m.residual)
    assert [clone.step(x) for x in trace[20:]] == [m.step(x) for x in trace[20:]]
    assert clone.finish() is m.finish() and clone.violations == m.violations


def test_bench_monitors_smoke() -> None:
    result = bench_monitors(n_steps=3000, seed=1)
    assert result["n_steps"] == 3000 and set(result["per_rule_us"]) == {"R1", "R2"}
    for key in ("per_step_us", "progression_per_step_us", "liveness_per_step_us"):
        assert 0 < result[key] < 100, (key, result[key])  # loose: a shared CI machine; the target is ~1 µs
    assert 0 < result["violations"]["R1"] < 3000
    with pytest.raises(ValueError):
        bench_monitors(n_steps=0)
