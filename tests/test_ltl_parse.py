"""Parser, printer and AST of the rule language (tprl_sumo.ltl)."""

from __future__ import annotations

import pickle

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tprl_sumo.rules import (
    FALSE,
    KNOWN_ATOMS,
    MAX_NESTING,
    TRUE,
    And,
    Atom,
    Const,
    Finally,
    Formula,
    FormulaError,
    Globally,
    Iff,
    Implies,
    Next,
    Not,
    Or,
    Until,
    atoms,
    has_future_operators,
    is_propositional,
    parse,
)

a, b, c = Atom("a"), Atom("b"), Atom("c")

# ---------------------------------------------------------------------------------------------------------------
# Random ASTs: a recursive strategy over three atoms, the constants and every operator.

_leaves = st.sampled_from([a, b, c, TRUE, FALSE])
_unary = [Not, Next, Globally, Finally]
_binary = [And, Or, Implies, Iff, Until]
formulas = st.recursive(
    _leaves,
    lambda kids: st.one_of(
        st.builds(lambda op, x: op(x), st.sampled_from(_unary), kids),
        st.builds(lambda op, x, y: op(x, y), st.sampled_from(_binary), kids, kids),
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(formulas)
def test_str_round_trips(f: Formula) -> None:
    text = str(f)
    assert parse(text) == f, text
    assert str(parse(text)) == text  # the printer is canonical


@settings(max_examples=100, deadline=None)
@given(formulas)
def test_ast_is_hashable_and_picklable(f: Formula) -> None:
    assert {f: 1}[parse(str(f))] == 1
    assert pickle.loads(pickle.dumps(f)) == f


# ---------------------------------------------------------------------------------------------------------------
# Tokens, keywords, constants


def test_paper_rules() -> None:
    r1 = parse("G(!dense -> rightmost_lane)", known_atoms=KNOWN_ATOMS)
    assert r1 == Globally(Implies(Not(Atom("dense")), Atom("rightmost_lane")))
    r2 = parse("G(lane_change -> sd_front)", known_atoms=KNOWN_ATOMS)
    assert r2 == Globally(Implies(Atom("lane_change"), Atom("sd_front")))
    assert str(r1) == "G(!dense -> rightmost_lane)"


@pytest.mark.parametrize(
    "text, expected",
    [
        ("Xpos", Atom("Xpos")),
        ("X pos", Next(Atom("pos"))),
        ("X(pos)", Next(Atom("pos"))),
        ("G!a", Globally(Not(a))),
        ("Ga", Atom("Ga")),
        ("aUb", Atom("aUb")),
        ("a U b", Until(a, b)),
        ("(a)U(b)", Until(a, b)),
        ("F_1", Atom("F_1")),
        ("_x9", Atom("_x9")),
        ("true", TRUE),
        ("false", FALSE),
        ("trueish", Atom("trueish")),
        ("True", Atom("True")),  # only lower-case true/false are constants
        ("X X a", Next(Next(a))),
        ("G F a", Globally(Finally(a))),
        ("!!a", Not(Not(a))),
        ("  a\t&\nb  ", And(a, b)),
        ("((a))", a),
    ],
)
def test_tokens_and_keywords(text: str, expected: Formula) -> None:
    assert parse(text) == expected


@pytest.mark.parametrize(
    "alias, canonical",
    [
        ("¬a", "!a"),
        ("~a", "!a"),
        ("a ∧ b", "a & b"),
        ("a && b", "a & b"),
        ("a ∨ b", "a | b"),
        ("a || b", "a | b"),
        ("a → b", "a -> b"),
        ("a ↔ b", "a <-> b"),
        ("○a", "X a"),
        ("□a", "G a"),
        ("◇a", "F a"),
        ("◊a", "F a"),
        ("□(¬dense → rightmost_lane)", "G(!dense -> rightmost_lane)"),
        ("□◇a∧○b", "G F a & X b"),
        ("a&&b||c", "a & b | c"),
    ],
)
def test_every_alias(alias: str, canonical: str) -> None:
    assert parse(alias) == parse(canonical)
    assert str(parse(alias)) == canonical


# ---------------------------------------------------------------------------------------------------------------
# Precedence and associativity


@pytest.mark.parametrize(
    "text, expected",
    [
        ("a U b U c", Until(a, Until(b, c))),
        ("a -> b -> c", Implies(a, Implies(b, c))),
        ("a <-> b <-> c", Iff(Iff(a, b), c)),
        ("a & b & c", And(And(a, b), c)),
        ("a | b | c", Or(Or(a, b), c)),
        ("!a U b", Until(Not(a), b)),
        ("a & b | c", Or(And(a, b), c)),
        ("a | b & c", Or(a, And(b, c))),
        ("G a & b", And(Globally(a), b)),
        ("a & b U c", And(a, Until(b, c))),
        ("a U b & c", And(Until(a, b), c)),
        ("a | b -> c", Implies(Or(a, b), c)),
        ("a -> b <-> c", Iff(Implies(a, b), c)),
        ("a <-> b -> c", Iff(a, Implies(b, c))),
        ("X a U b", Until(Next(a), b)),
        ("!G a", Not(Globally(a))),
        ("G(a -> b) & F c", And(Globally(Implies(a, b)), Finally(c))),
        ("(a -> b) -> c", Implies(Implies(a, b), c)),
        ("(a U b) U c", Until(Until(a, b), c)),
        ("a & (b & c)", And(a, And(b, c))),
    ],
)
def test_precedence(text: str, expected: Formula) -> None:
    assert parse(text) == expected
    assert parse(str(expected)) == expected


@pytest.mark.parametrize(
    "f, text",
    [
        (Globally(Implies(a, b)), "G(a -> b)"),
        (Next(And(a, b)), "X(a & b)"),
        (Not(Or(a, b)), "!(a | b)"),
        (Not(Next(a)), "!X a"),
        (Until(Until(a, b), c), "(a U b) U c"),
        (Implies(Implies(a, b), c), "(a -> b) -> c"),
        (Iff(a, Iff(b, c)), "a <-> (b <-> c)"),
        (And(a, Or(b, c)), "a & (b | c)"),
    ],
)
def test_printer_parentheses(f: Formula, text: str) -> None:
    assert str(f) == text


# ---------------------------------------------------------------------------------------------------------------
# Errors: exact columns and messages


@pytest.mark.parametrize(
    "text, column, message",
    [
        ("", 1, "column 1: expected an atom, '(' or a unary operator, got end of input (the formula is empty)"),
        ("   ", 4, "column 4: expected an atom, '(' or a unary operator, got end of input (the formula is empty)"),
        ("G(a & )", 7, "column 7: expected an atom, '(' or a unary operator, got ')'"),
        ("a &", 4, "column 4: expected an atom, '(' or a unary operator, got end of input"),
        ("()", 2, "column 2: expected an atom, '(' or a unary operator, got ')'"),
        ("a U", 4, "column 4: expected an atom, '(' or a unary operator, got end of input"),
        ("& a", 1, "column 1: expected an atom, '(' or a unary operator, got '&'"),
        ("a ∧ ∨ b", 5, "column 5: expected an atom, '(' or a unary operator, got '∨'"),
        (
            "G(a -> b",
            9,
            "column 9: expected a binary operator or ')', got end of input (the '(' at column 2 is not closed)",
        ),
        (
            "((a)",
            5,
            "column 5: expected a binary operator or ')', got end of input (the '(' at column 1 is not closed)",
        ),
        ("(a b)", 4, "column 4: expected a binary operator or ')', got atom 'b'"),
        ("a)", 2, "column 2: expected a binary operator or end of input, got ')' (no '(' to match)"),
        ("G(a) b", 6, "column 6: expected a binary operator or end of input, got atom 'b'"),
        ("a b", 3, "column 3: expected a binary operator or end of input, got atom 'b'"),
        ("a $ b", 3, "column 3: expected a binary operator or end of input, got invalid character '$'"),
        ("$", 1, "column 1: expected an atom, '(' or a unary operator, got invalid character '$'"),
        ("G(é)", 3, "column 3: expected an atom, '(' or a unary operator, got invalid character 'é'"),
        (
            "a - b",
            3,
            "column 3: expected a binary operator or end of input, got invalid character '-' (did you mean '->'?)",
        ),
        (
            "a <- b",
            3,
            "column 3: expected a binary operator or end of input, got invalid character '<' (did you mean '<->'?)",
        ),
        (
            "XG a",
            4,
            "column 4: expected a binary operator or end of input, got atom 'a' "
            "('XG' is one atom; write 'X G' for operators)",
        ),
        ("a & 1b", 5, "column 5: expected an atom, '(' or a unary operator, got invalid character '1'"),
    ],
)
def test_parse_errors(text: str, column: int, message: str) -> None:
    with pytest.raises(FormulaError) as info:
        parse(text)
    err = info.value
    assert str(err) == message
    assert err.column == column
    assert err.text == text
    assert message.startswith(f"column {column}: expected {err.expected}, got {err.got}")


def test_formula_error_is_value_error_and_picklable() -> None:
    with pytest.raises(ValueError):
        parse("a &")
    try:
        parse("a &")
    except FormulaError as err:
        clone = pickle.loads(pickle.dumps(err))
        assert (str(clone), clone.column, clone.expected, clone.got) == (str(err), 4, err.expected, err.got)


def test_unknown_atom_lists_known_ones() -> None:
    with pytest.raises(FormulaError) as info:
        parse("G(desne -> rightmost_lane)", known_atoms=KNOWN_ATOMS)
    err = info.value
    assert err.column == 3
    assert err.expected == "a known atom"
    assert str(err) == (
        "column 3: unknown atom 'desne'; known atoms: behind, braking_hard, dense, faster_than_left, in_front, "
        "lane_change, left, right, rightmost_lane, sd_front, sd_rear, speed_limit_ok; did you mean 'dense'?"
    )


def test_unknown_atom_without_close_match_and_constants_always_allowed() -> None:
    with pytest.raises(FormulaError) as info:
        parse("a & zzz", known_atoms=["a", "b"])
    assert str(info.value) == "column 5: unknown atom 'zzz'; known atoms: a, b"
    assert parse("true -> a", known_atoms=["a"]) == Implies(TRUE, a)
    with pytest.raises(FormulaError, match="known atoms: \\(none\\)"):
        parse("a", known_atoms=[])


def test_nesting_limit() -> None:
    parse("!" * (MAX_NESTING - 1) + "a")
    with pytest.raises(FormulaError, match=f"nested more than {MAX_NESTING} levels"):
        parse("!" * (MAX_NESTING + 5) + "a")
    with pytest.raises(FormulaError, match="nested more than"):
        parse("(" * 200 + "a" + ")" * 200)
    with pytest.raises(FormulaError, match="nested more than"):
        parse(" & ".join(["a"] * (MAX_NESTING + 5)))  # a left-deep tree is deep too


def test_parse_rejects_non_text() -> None:
    with pytest.raises(TypeError, match="needs a str"):
        parse(Atom("a"))  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------------------
# AST helpers


def test_node_validation() -> None:
    with pytest.raises(ValueError, match="atom name"):
        Atom("X")
    with pytest.raises(ValueError, match="atom name"):
        Atom("a b")
    with pytest.raises(TypeError, match="Formula operands"):
        And(a, "b")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="bool"):
        Const(1)  # type: ignore[arg-type]
    assert Not(a) != Next(a)
    assert parse("a") == Atom("a") and hash(parse("G a")) == hash(Globally(a))


def test_atoms_and_operator_queries() -> None:
    f = parse("G(!dense -> rightmost_lane) & F(a U b) & true")
    assert atoms(f) == {"dense", "rightmost_lane", "a", "b"}
    assert atoms(TRUE) == frozenset()
    assert has_future_operators(f)
    assert not has_future_operators(parse("!dense -> rightmost_lane"))
    assert is_propositional(parse("a <-> (b | !c)"))
    for text in ("X a", "G a", "F a", "a U b", "!(a & X b)"):
        assert has_future_operators(parse(text)) and not is_propositional(parse(text))


def test_pickled_formula_works_in_a_process_with_another_hash_seed() -> None:
    """Cached hashes must not travel: string hashes differ between processes (PYTHONHASHSEED)."""
    import os
    import subprocess
    import sys

    text = "G(!dense -> rightmost_lane) & F(a U b)"
    code = (
        "import pickle, sys; from tprl_sumo.rules import parse; "
        f"sys.stdout.buffer.write(pickle.dumps(parse({text!r})))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    blob = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True).stdout
    loaded = pickle.loads(blob)
    assert loaded == parse(text) and hash(loaded) == hash(parse(text))
    assert {parse(text): "ok"}[loaded] == "ok"
