"""LTLf semantics of holds() / truth_values() against a brute-force evaluator written from the definitions.

The reference evaluator below works on nested tuples, not on tprl_sumo's AST, and shares no code with
tprl_sumo.ltl: each random formula is rendered to text (with randomly chosen operator spellings), parsed by
the library and evaluated by both sides.
"""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tprl_sumo.rules import MissingAtomError, holds, parse, truth_values

ATOMS = ("a", "b", "c")
UNARY = ("not", "X", "G", "F")
BINARY = ("and", "or", "implies", "iff", "U")
SPELLINGS = {
    "not": ["!", "~", "¬"],
    "X": ["X", "○"],
    "G": ["G", "□"],
    "F": ["F", "◇", "◊"],
    "and": ["&", "&&", "∧"],
    "or": ["|", "||", "∨"],
    "implies": ["->", "→"],
    "iff": ["<->", "↔"],
    "U": ["U"],
}

tuple_formulas = st.recursive(
    st.one_of(st.sampled_from([("atom", x) for x in ATOMS]), st.sampled_from([("true",), ("false",)])),
    lambda kids: st.one_of(
        st.tuples(st.sampled_from(UNARY), kids),
        st.tuples(st.sampled_from(BINARY), kids, kids),
    ),
    max_leaves=10,
)
traces = st.lists(st.fixed_dictionaries({x: st.booleans() for x in ATOMS}), min_size=1, max_size=8)


def render(f: tuple, rnd: random.Random) -> str:
    """Fully parenthesised text with a random spelling of each operator."""
    op = f[0]
    if op == "atom":
        return f[1]
    if op in ("true", "false"):
        return op
    spelling = rnd.choice(SPELLINGS[op])
    if op in UNARY:
        return f"{spelling}({render(f[1], rnd)})"
    return f"({render(f[1], rnd)}) {spelling} ({render(f[2], rnd)})"


def sat(f: tuple, w: list[dict[str, bool]], i: int) -> bool:
    """w, i |= f, straight from the LTLf definitions (De Giacomo & Vardi 2013); positions 0 .. len(w)-1."""
    n = len(w)
    op = f[0]
    if op == "atom":
        return w[i][f[1]]
    if op == "true":
        return True
    if op == "false":
        return False
    if op == "not":
        return not sat(f[1], w, i)
    if op == "and":
        return sat(f[1], w, i) and sat(f[2], w, i)
    if op == "or":
        return sat(f[1], w, i) or sat(f[2], w, i)
    if op == "implies":
        return (not sat(f[1], w, i)) or sat(f[2], w, i)
    if op == "iff":
        return sat(f[1], w, i) == sat(f[2], w, i)
    if op == "X":
        return i + 1 < n and sat(f[1], w, i + 1)
    if op == "G":
        return all(sat(f[1], w, j) for j in range(i, n))
    if op == "F":
        return any(sat(f[1], w, j) for j in range(i, n))
    if op == "U":
        return any(sat(f[2], w, j) and all(sat(f[1], w, k) for k in range(i, j)) for j in range(i, n))
    raise AssertionError(op)


@settings(max_examples=250, deadline=None)
@given(tuple_formulas, traces, st.randoms(use_true_random=False))
def test_holds_matches_brute_force(f: tuple, w: list[dict[str, bool]], rnd: random.Random) -> None:
    formula = parse(render(f, rnd))
    expected = [sat(f, w, t) for t in range(len(w))]
    assert [holds(formula, w, t) for t in range(len(w))] == expected
    assert truth_values(formula, w).tolist() == expected


@settings(max_examples=60, deadline=None)
@given(tuple_formulas, traces, st.randoms(use_true_random=False))
def test_printed_formula_means_the_same(f: tuple, w: list[dict[str, bool]], rnd: random.Random) -> None:
    formula = parse(render(f, rnd))
    reparsed = parse(str(formula))
    assert truth_values(reparsed, w).tolist() == [sat(f, w, t) for t in range(len(w))]


def _trace(**columns: str) -> list[dict[str, bool]]:
    """Trace from strings of 0/1 per atom: _trace(a="0110") is a four-step trace."""
    n = len(next(iter(columns.values())))
    return [{name: bits[i] == "1" for name, bits in columns.items()} for i in range(n)]


@pytest.mark.parametrize(
    "text, columns, expected",
    [
        ("X a", {"a": "01"}, [True, False]),  # strong next is false at the last step
        ("X true", {"a": "000"}, [True, True, False]),
        ("!X true", {"a": "000"}, [False, False, True]),  # "this is the last step"
        ("G a", {"a": "1011"}, [False, False, True, True]),
        ("F a", {"a": "0100"}, [True, True, False, False]),
        ("a U b", {"a": "1100", "b": "0010"}, [True, True, True, False]),
        ("a U b", {"a": "1111", "b": "0000"}, [False, False, False, False]),  # strong until: b must come
        ("a U b", {"a": "0000", "b": "1000"}, [True, False, False, False]),  # b now suffices, a not needed
        ("G(a -> X b)", {"a": "0100", "b": "0010"}, [True, True, True, True]),
        ("G(a -> X b)", {"a": "0001", "b": "0000"}, [False, False, False, False]),  # X b fails at the end
        ("G(!dense -> rightmost_lane)", {"dense": "0011", "rightmost_lane": "1100"}, [True] * 4),
        ("G(!dense -> rightmost_lane)", {"dense": "0000", "rightmost_lane": "1011"}, [False, False, True, True]),
    ],
)
def test_worked_examples(text: str, columns: dict[str, str], expected: list[bool]) -> None:
    w = _trace(**columns)
    assert truth_values(text, w).tolist() == expected
    assert [holds(text, w, t) for t in range(len(w))] == expected


def test_long_trace_is_linear_not_exponential() -> None:
    rng = np.random.default_rng(0)
    w = [{"a": bool(x), "b": bool(y)} for x, y in rng.random((20_000, 2)) < 0.5]
    nested = "G(a -> F(b U (a & X X b)))"
    values = truth_values(nested, w)
    assert values.shape == (20_000,)
    assert holds(nested, w, 19_999) == bool(values[-1])


def test_bad_traces_and_positions() -> None:
    w = [{"a": True}, {"a": False}]
    with pytest.raises(ValueError, match="non-empty trace"):
        holds("a", [])
    with pytest.raises(ValueError, match="non-empty trace"):
        truth_values("a", [])
    with pytest.raises(ValueError, match=r"t=2 is outside the trace: valid steps are 0\.\.1 \(length 2\)"):
        holds("a", w, 2)
    with pytest.raises(ValueError, match="t=-1 is outside"):
        holds("a", w, -1)
    with pytest.raises(TypeError, match="int step index"):
        holds("a", w, 0.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="Formula or a formula text"):
        holds(3, w)  # type: ignore[arg-type]


def test_missing_atom_names_atom_and_step() -> None:
    w = [{"a": True, "b": True}, {"a": True}, {"a": False}]
    with pytest.raises(MissingAtomError) as info:
        holds("G(a -> b)", w)
    err = info.value
    assert (err.atom, err.step) == ("b", 1)
    assert isinstance(err, KeyError) and isinstance(err, ValueError)
    assert str(err) == "step 1 has no label 'b' (the formula 'G(a -> b)' needs it)"
    # Only steps from t on are read (step 0 lacks 'a' here), and extra keys are ignored.
    assert holds("G a", [{}, {"a": True, "b": False}, {"a": True}], 1) is True


def test_numpy_and_int_labels_use_truthiness() -> None:
    w = [{"a": np.bool_(True)}, {"a": 1}, {"a": 0}]
    assert truth_values("a", w).tolist() == [True, True, False]
    assert holds("F !a", w) is True
