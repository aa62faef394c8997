"""LTL over finite traces (LTLf): formula language, parser, printer and offline evaluation.

Traffic rules are written as text in scenario files (``G(!dense -> rightmost_lane)``), so the language needs a
parser with precise error messages, an AST that is hashable (the online monitor memoises on it) and a printer
whose output parses back to the same AST. Semantics follow De Giacomo & Vardi (2013), "Linear Temporal Logic and
Linear Dynamic Logic on Finite Traces": traces are non-empty and finite, and ``X f`` is false at the last step.

Grammar (tightest binding first; see docs/rules.md)::

    formula := iff
    iff     := implies ('<->' implies)*         left-associative
    implies := or ('->' implies)?               right-associative
    or      := and ('|' and)*
    and     := until ('&' until)*
    until   := unary ('U' until)?               right-associative
    unary   := ('!' | 'X' | 'G' | 'F') unary | primary
    primary := ATOM | 'true' | 'false' | '(' formula ')'
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, TypeVar

import numpy as np

__all__ = [
    "KNOWN_ATOMS",
    "MAX_NESTING",
    "Formula",
    "Atom",
    "Const",
    "TRUE",
    "FALSE",
    "Not",
    "And",
    "Or",
    "Implies",
    "Iff",
    "Next",
    "Globally",
    "Finally",
    "Until",
    "FormulaError",
    "MissingAtomError",
    "parse",
    "holds",
    "truth_values",
    "atoms",
    "has_future_operators",
    "is_propositional",
]

#: Atomic propositions the label functions compute for every ego (see docs/rules.md, "Labels"). Scenario
#: validation parses rules with ``known_atoms=KNOWN_ATOMS`` so that a typo is an error, not a silently-false atom.
KNOWN_ATOMS: frozenset[str] = frozenset(
    {"dense", "right", "left", "in_front", "behind", "sd_front", "sd_rear", "lane_change", "rightmost_lane"}
)

#: Deepest allowed nesting (operators and parentheses). Keeps every recursive pass (printing, equality, hashing,
#: progression) far below Python's recursion limit; real traffic rules nest a handful of levels.
MAX_NESTING = 100

_KEYWORDS = {"true", "false", "X", "G", "F", "U"}


# ----------------------------------------------------------------------------------------------------------------
# AST
# ----------------------------------------------------------------------------------------------------------------


class Formula:
    """Base class of all formula nodes: immutable, hashable, compared structurally; ``str()`` is parseable.

    Each node caches its hash (children's hashes are cached too), so dict and memo lookups cost O(1) instead of a
    walk over the tree; pickling rebuilds nodes through their constructor, so the cache never crosses processes.
    """

    __slots__ = ()
    # declared for type checkers: every concrete node is a dataclass (see _node) with a cached `_hash` field
    __dataclass_fields__: ClassVar[dict[str, Any]]
    _hash: int

    def __str__(self) -> str:
        return _format(self)

    def __hash__(self) -> int:
        return self._hash  # stored once, at construction (_seal)

    def __reduce__(self) -> tuple:
        # Rebuild through the constructor: the cached hash is recomputed in the receiving process.
        return (type(self), tuple(getattr(self, f.name) for f in dataclasses.fields(self) if f.init))

    def __copy__(self) -> Formula:
        return self  # immutable

    def __deepcopy__(self, memo: dict) -> Formula:
        return self


if TYPE_CHECKING:
    from typing import dataclass_transform  # Python 3.11+
else:
    def dataclass_transform(**_kwargs):  # only informs type checkers
        return lambda decorator: decorator

_N = TypeVar("_N", bound=Formula)


@dataclass_transform(frozen_default=True, field_specifiers=(field,))
def _node(cls: type[_N]) -> type[_N]:
    """Make ``cls`` a frozen slotted dataclass whose hash is the cached ``_hash`` field."""
    cls = dataclass(frozen=True, slots=True)(cls)
    del cls.__hash__  # the generated (recursive) hash: Formula.__hash__ returns the cached one
    return cls


def _seal(node: Formula, *parts: object) -> None:
    """Store the node's hash once, at construction."""
    object.__setattr__(node, "_hash", hash((type(node).__name__, *parts)))


def _check_child(owner: str, value: object) -> None:
    if not isinstance(value, Formula):
        raise TypeError(f"{owner} needs Formula operands, got {value!r}")


@_node
class Atom(Formula):
    """An atomic proposition, e.g. ``dense``; its truth at a step is read from the trace's mapping."""

    name: str
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Only names the tokenizer would read back as one atom, so str() always round-trips.
        if not (isinstance(self.name, str) and _is_identifier(self.name)) or self.name in _KEYWORDS:
            raise ValueError(
                f"atom name must match [A-Za-z_][A-Za-z0-9_]* and not be a keyword "
                f"({', '.join(sorted(_KEYWORDS))}), got {self.name!r}"
            )
        _seal(self, self.name)


@_node
class Const(Formula):
    """The constants ``true`` and ``false``."""

    value: bool
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.value, bool):
            raise TypeError(f"Const needs a bool, got {self.value!r}")
        _seal(self, self.value)


class _Unary(Formula):
    __slots__ = ()
    arg: Formula  # a field of each subclass

    def __post_init__(self) -> None:
        _check_child(type(self).__name__, self.arg)
        _seal(self, self.arg)


class _Binary(Formula):
    __slots__ = ()
    left: Formula  # fields of each subclass
    right: Formula

    def __post_init__(self) -> None:
        _check_child(type(self).__name__, self.left)
        _check_child(type(self).__name__, self.right)
        _seal(self, self.left, self.right)


@_node
class Not(_Unary):
    """``!arg``."""

    arg: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Next(_Unary):
    """``X arg``: arg holds at the next step, which must exist (strong next)."""

    arg: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Globally(_Unary):
    """``G arg``: arg holds at every step from now to the end of the trace."""

    arg: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Finally(_Unary):
    """``F arg``: arg holds at some step from now to the end of the trace."""

    arg: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class And(_Binary):
    """``left & right``."""

    left: Formula
    right: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Or(_Binary):
    """``left | right``."""

    left: Formula
    right: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Implies(_Binary):
    """``left -> right``."""

    left: Formula
    right: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Iff(_Binary):
    """``left <-> right``."""

    left: Formula
    right: Formula
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Until(_Binary):
    """``left U right``: right holds at some step j >= now and left at every step before j (strong until)."""

    left: Formula
    right: Formula
    _hash: int = field(init=False, repr=False, compare=False)


TRUE = Const(True)
FALSE = Const(False)

_UNARY_TYPES = (Not, Next, Globally, Finally)
_BINARY_TYPES = (And, Or, Implies, Iff, Until)
_TEMPORAL_TYPES = (Next, Globally, Finally, Until)


def _children(f: Formula) -> tuple[Formula, ...]:
    if isinstance(f, _UNARY_TYPES):
        return (f.arg,)
    if isinstance(f, _BINARY_TYPES):
        return (f.left, f.right)
    return ()


def _walk(f: Formula) -> Iterable[Formula]:
    """Every node of ``f`` (pre-order), without recursion."""
    stack = [f]
    while stack:
        node = stack.pop()
        yield node
        stack.extend(reversed(_children(node)))


def atoms(formula: Formula) -> frozenset[str]:
    """Names of the atomic propositions in ``formula`` (what a trace step must provide)."""
    return frozenset(node.name for node in _walk(formula) if isinstance(node, Atom))


def has_future_operators(formula: Formula) -> bool:
    """True when ``formula`` contains ``X``, ``G``, ``F`` or ``U`` (the language has no past operators)."""
    return any(isinstance(node, _TEMPORAL_TYPES) for node in _walk(formula))


def is_propositional(formula: Formula) -> bool:
    """True when ``formula`` has no temporal operator: its truth at a step depends on that step's labels only."""
    return not has_future_operators(formula)


def _height(f: Formula) -> int:
    """Nesting depth of ``f`` (an atom has height 1), computed without recursion."""
    best = 0
    stack = [(f, 1)]
    while stack:
        node, depth = stack.pop()
        best = max(best, depth)
        stack.extend((child, depth + 1) for child in _children(node))
    return best


# ----------------------------------------------------------------------------------------------------------------
# Printer
# ----------------------------------------------------------------------------------------------------------------

# Binding strength: higher binds tighter. Unary operators are 6, atoms and constants 7.
_BINARY_SYNTAX: dict[type, tuple[str, int, bool]] = {  # type -> (operator, precedence, right-associative)
    Iff: ("<->", 1, False),
    Implies: ("->", 2, True),
    Or: ("|", 3, False),
    And: ("&", 4, False),
    Until: ("U", 5, True),
}
_UNARY_KEYWORD = {Not: "!", Next: "X", Globally: "G", Finally: "F"}
_UNARY_PREC = 6


def _prec(f: Formula) -> int:
    syntax = _BINARY_SYNTAX.get(type(f))
    if syntax is not None:
        return syntax[1]
    return _UNARY_PREC if isinstance(f, _UNARY_TYPES) else 7


def _format(f: Formula) -> str:
    """Text with the fewest parentheses that still parses back to exactly ``f``."""
    if isinstance(f, Atom):
        return f.name
    if isinstance(f, Const):
        return "true" if f.value else "false"
    if isinstance(f, _UNARY_TYPES):
        inner = _format(f.arg)
        keyword = _UNARY_KEYWORD[type(f)]
        if _prec(f.arg) < _UNARY_PREC:
            return f"{keyword}({inner})"
        # A letter operator needs a space or `X a` would read as the atom `Xa`.
        return f"{keyword}{inner}" if keyword == "!" else f"{keyword} {inner}"
    op, prec, right_assoc = _BINARY_SYNTAX[type(f)]
    assert isinstance(f, _Binary)
    left, right = _format(f.left), _format(f.right)
    lp, rp = _prec(f.left), _prec(f.right)
    if lp < prec or (lp == prec and right_assoc):
        left = f"({left})"
    if rp < prec or (rp == prec and not right_assoc):
        right = f"({right})"
    return f"{left} {op} {right}"


# ----------------------------------------------------------------------------------------------------------------
# Tokenizer and parser
# ----------------------------------------------------------------------------------------------------------------


class FormulaError(ValueError):
    """A formula text that does not parse, or names an unknown atom.

    Attributes: ``column`` (1-based character position in the text), ``expected`` (what the parser wanted there),
    ``got`` (a description of what it found), ``text`` (the whole formula text).
    """

    def __init__(self, message: str, column: int, expected: str, got: str = "", text: str = "") -> None:
        super().__init__(message, column, expected, got, text)
        self.message = message
        self.column = column
        self.expected = expected
        self.got = got
        self.text = text

    def __str__(self) -> str:
        return self.message


class MissingAtomError(KeyError, ValueError):
    """A trace step (or the labels given to a monitor) lacks an atom the formula needs.

    Both a ``KeyError`` (a key is missing) and a ``ValueError`` (the trace is invalid input). Attributes: ``atom``,
    ``step`` (0-based index of the step in the trace / since the monitor's reset).
    """

    def __init__(self, atom: str, step: int, context: str = "") -> None:
        super().__init__(atom, step, context)
        self.atom = atom
        self.step = step
        self.context = context

    def __str__(self) -> str:
        where = f" {self.context}" if self.context else ""
        return f"step {self.step} has no label {self.atom!r}{where}"


class _Tok(NamedTuple):
    kind: str  # ATOM, TRUE, FALSE, NOT, X, G, F, U, AND, OR, IMPLIES, IFF, LPAREN, RPAREN, END, BAD
    text: str
    column: int  # 1-based


# Longest spelling first, so `<->` wins over `<` and `&&` over `&`.
_SYMBOLS: tuple[tuple[str, str], ...] = (
    ("<->", "IFF"),
    ("->", "IMPLIES"),
    ("&&", "AND"),
    ("||", "OR"),
    ("!", "NOT"),
    ("~", "NOT"),
    ("¬", "NOT"),
    ("&", "AND"),
    ("∧", "AND"),
    ("|", "OR"),
    ("∨", "OR"),
    ("→", "IMPLIES"),
    ("↔", "IFF"),
    ("○", "X"),
    ("□", "G"),
    ("◇", "F"),
    ("◊", "F"),
    ("(", "LPAREN"),
    (")", "RPAREN"),
)
_WORDS = {"true": "TRUE", "false": "FALSE", "X": "X", "G": "G", "F": "F", "U": "U"}
_IDENT_START = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_")
_IDENT_CHARS = _IDENT_START | frozenset("0123456789")
_BAD_HINTS = {
    "-": " (did you mean '->'?)",
    "<": " (did you mean '<->'?)",
    "=": " (did you mean '->' or '<->'?)",
}


def _is_identifier(name: str) -> bool:
    return bool(name) and name[0] in _IDENT_START and all(c in _IDENT_CHARS for c in name)


def _tokenize(text: str) -> list[_Tok]:
    """Tokens of ``text``, ending with END; an invalid character becomes a BAD token (the parser reports it)."""
    tokens: list[_Tok] = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
            continue
        if c in _IDENT_START:
            j = i + 1
            while j < n and text[j] in _IDENT_CHARS:
                j += 1
            word = text[i:j]
            tokens.append(_Tok(_WORDS.get(word, "ATOM"), word, i + 1))
            i = j
            continue
        for spelling, kind in _SYMBOLS:
            if text.startswith(spelling, i):
                tokens.append(_Tok(kind, spelling, i + 1))
                i += len(spelling)
                break
        else:
            tokens.append(_Tok("BAD", c, i + 1))
            break  # nothing after an invalid character is worth reading
    tokens.append(_Tok("END", "", n + 1))
    return tokens


_EXPECT_OPERAND = "an atom, '(' or a unary operator"
_EXPECT_AFTER_TOP = "a binary operator or end of input"
_EXPECT_AFTER_GROUP = "a binary operator or ')'"

_UNARY_NODES: dict[str, Callable[[Formula], Formula]] = {"NOT": Not, "X": Next, "G": Globally, "F": Finally}
# token kind -> (precedence, right-associative, node type); precedences match _BINARY_SYNTAX.
_BINARY_TOKENS: dict[str, tuple[int, bool, Callable[[Formula, Formula], Formula]]] = {
    "IFF": (1, False, Iff),
    "IMPLIES": (2, True, Implies),
    "OR": (3, False, Or),
    "AND": (4, False, And),
    "U": (5, True, Until),
}


def _describe(tok: _Tok) -> str:
    if tok.kind == "END":
        return "end of input"
    if tok.kind == "ATOM":
        return f"atom {tok.text!r}"
    if tok.kind == "BAD":
        return f"invalid character {tok.text!r}"
    return repr(tok.text)


class _Parser:
    """Recursive descent with precedence climbing for the binary operators."""

    def __init__(self, text: str, known_atoms: frozenset[str] | None) -> None:
        self.text = text
        self.known = known_atoms
        self.tokens = _tokenize(text)
        self.pos = 0
        self.depth = 0

    def peek(self) -> _Tok:
        return self.tokens[self.pos]

    def fail(self, tok: _Tok, expected: str, hint: str = "") -> FormulaError:
        got = _describe(tok)
        if tok.kind == "BAD":
            hint = _BAD_HINTS.get(tok.text, "") + hint
        message = f"column {tok.column}: expected {expected}, got {got}{hint}"
        return FormulaError(message, tok.column, expected, got, self.text)

    def enter(self, tok: _Tok) -> None:
        self.depth += 1
        if self.depth > MAX_NESTING:
            expected = f"at most {MAX_NESTING} levels of nesting"
            raise FormulaError(
                f"column {tok.column}: formula nested more than {MAX_NESTING} levels deep",
                tok.column,
                expected,
                _describe(tok),
                self.text,
            )

    def parse(self) -> Formula:
        result = self.expr(1)
        tok = self.peek()
        if tok.kind != "END":
            hint = ""
            if tok.kind == "RPAREN":
                hint = " (no '(' to match)"
            elif self.pos > 0:
                hint = _glued_keyword_hint(self.tokens[self.pos - 1])
            raise self.fail(tok, _EXPECT_AFTER_TOP, hint)
        if _height(result) > MAX_NESTING:
            raise FormulaError(
                f"column 1: formula nested more than {MAX_NESTING} levels deep",
                1,
                f"at most {MAX_NESTING} levels of nesting",
                "",
                self.text,
            )
        return result

    def expr(self, min_prec: int) -> Formula:
        self.enter(self.peek())
        left = self.unary()
        while True:
            tok = self.peek()
            info = _BINARY_TOKENS.get(tok.kind)
            if info is None or info[0] < min_prec:
                break
            prec, right_assoc, node = info
            self.pos += 1
            right = self.expr(prec if right_assoc else prec + 1)
            left = node(left, right)
        self.depth -= 1
        return left

    def unary(self) -> Formula:
        tok = self.peek()
        node = _UNARY_NODES.get(tok.kind)
        if node is None:
            return self.primary()
        self.enter(tok)
        self.pos += 1
        result = node(self.unary())
        self.depth -= 1
        return result

    def primary(self) -> Formula:
        tok = self.peek()
        if tok.kind == "ATOM":
            if self.known is not None and tok.text not in self.known:
                raise _unknown_atom(tok, self.known, self.text)
            self.pos += 1
            return Atom(tok.text)
        if tok.kind in ("TRUE", "FALSE"):
            self.pos += 1
            return TRUE if tok.kind == "TRUE" else FALSE
        if tok.kind == "LPAREN":
            self.pos += 1
            inner = self.expr(1)
            close = self.peek()
            if close.kind != "RPAREN":
                hint = f" (the '(' at column {tok.column} is not closed)" if close.kind == "END" else ""
                raise self.fail(close, _EXPECT_AFTER_GROUP, hint or _glued_keyword_hint(self.tokens[self.pos - 1]))
            self.pos += 1
            return inner
        hint = " (the formula is empty)" if tok.kind == "END" and not self.text.strip() else ""
        raise self.fail(tok, _EXPECT_OPERAND, hint)


def _glued_keyword_hint(previous: _Tok) -> str:
    """Hint for `XG a` or `Ga`: letters glued together form one atom, not operators."""
    if previous.kind == "ATOM" and len(previous.text) > 1 and set(previous.text) <= set("XGFU"):
        spaced = " ".join(previous.text)
        return f" ({previous.text!r} is one atom; write {spaced!r} for operators)"
    return ""


def _unknown_atom(tok: _Tok, known: frozenset[str], text: str) -> FormulaError:
    listing = ", ".join(sorted(known)) if known else "(none)"
    message = f"column {tok.column}: unknown atom {tok.text!r}; known atoms: {listing}"
    close = difflib.get_close_matches(tok.text, sorted(known), n=1)
    if close:
        message += f"; did you mean {close[0]!r}?"
    return FormulaError(message, tok.column, "a known atom", f"atom {tok.text!r}", text)


def parse(text: str, known_atoms: Iterable[str] | None = None) -> Formula:
    """Parse a rule text such as ``"G(!dense -> rightmost_lane)"`` into a :class:`Formula`.

    ``known_atoms``: when given, any other atom is rejected (typos in scenario files must not silently become
    always-false atoms). Raises :class:`FormulaError` with the 1-based column of the problem.
    """
    if not isinstance(text, str):
        raise TypeError(f"parse() needs a str, got {type(text).__name__}: {text!r}")
    known = None if known_atoms is None else frozenset(known_atoms)
    return _Parser(text, known).parse()


# ----------------------------------------------------------------------------------------------------------------
# Offline evaluation (LTLf)
# ----------------------------------------------------------------------------------------------------------------

Trace = Sequence[Mapping[str, object]]
FormulaLike = Formula | str


def _as_formula(formula: FormulaLike) -> Formula:
    if isinstance(formula, Formula):
        return formula
    if isinstance(formula, str):
        return parse(formula)
    raise TypeError(f"expected a Formula or a formula text, got {type(formula).__name__}: {formula!r}")


# One instruction of an evaluation program: (op, a, b). `a` is the atom's name (op "atom"), the constant (op
# "const") or the program index of the (left) operand; `b` is the program index of the right operand, else None.
_Instr = tuple[str, Any, Any]


@functools.lru_cache(maxsize=1024)
def _plan(formula: Formula) -> tuple[_Instr, ...]:
    """Evaluation program of ``formula``: distinct subformulas children-first, operands as program indices.

    Built once per formula (iteratively, so depth is no concern); shared subtrees are evaluated once.
    """
    index: dict[Formula, int] = {}
    program: list[_Instr] = []
    stack: list[tuple[Formula, bool]] = [(formula, False)]
    while stack:
        node, expanded = stack.pop()
        if node in index:
            continue
        if not expanded:
            stack.append((node, True))
            stack.extend((child, False) for child in _children(node))
            continue
        if isinstance(node, Atom):
            op: _Instr = ("atom", node.name, None)
        elif isinstance(node, Const):
            op = ("const", node.value, None)
        elif isinstance(node, _UNARY_TYPES):
            op = (type(node).__name__, index[node.arg], None)
        else:
            assert isinstance(node, _Binary)
            op = (type(node).__name__, index[node.left], index[node.right])
        index[node] = len(program)
        program.append(op)
    return tuple(program)


def _next_index(mask: np.ndarray) -> np.ndarray:
    """For each i, the smallest j >= i with mask[j], or len(mask) when there is none."""
    n = len(mask)
    idx = np.where(mask, np.arange(n), n)
    return np.minimum.accumulate(idx[::-1])[::-1]


def _evaluate(formula: Formula, trace: Trace, start: int) -> np.ndarray:
    """Truth of ``formula`` at every position of the suffix ``trace[start:]`` (index 0 = step ``start``).

    One vectorised pass over the trace per distinct subformula (the temporal ones are backward scans written as
    reversed cumulative and/or/min): O(|formula| * |trace|).
    """
    n = len(trace) - start
    v: list[np.ndarray] = []
    out: np.ndarray
    for op, x, y in _plan(formula):
        if op == "atom":
            try:
                out = np.fromiter((bool(trace[i][x]) for i in range(start, start + n)), dtype=bool, count=n)
            except KeyError:
                missing = next(i for i in range(start, start + n) if x not in trace[i])
                raise MissingAtomError(x, missing, f"(the formula {str(formula)!r} needs it)") from None
        elif op == "const":
            out = np.full(n, x, dtype=bool)
        elif op == "Not":
            out = ~v[x]
        elif op == "And":
            out = v[x] & v[y]
        elif op == "Or":
            out = v[x] | v[y]
        elif op == "Implies":
            out = ~v[x] | v[y]
        elif op == "Iff":
            out = v[x] == v[y]
        elif op == "Next":
            out = np.zeros(n, dtype=bool)  # strong next: false at the last step
            out[:-1] = v[x][1:]
        elif op == "Globally":
            out = np.logical_and.accumulate(v[x][::-1])[::-1]
        elif op == "Finally":
            out = np.logical_or.accumulate(v[x][::-1])[::-1]
        elif op == "Until":
            # Holds at i iff the first j >= i with the right operand comes no later than the first k >= i
            # where the left operand fails.
            first_right = _next_index(v[y])
            first_not_left = _next_index(~v[x])
            out = (first_right < n) & (first_right <= first_not_left)
        else:  # pragma: no cover - _plan emits only the ops above
            raise AssertionError(op)
        v.append(out)
    return v[-1]


def truth_values(formula: FormulaLike, trace: Trace) -> np.ndarray:
    """Boolean array: element t is ``holds(formula, trace, t)`` for every step t (offline evaluation, replays)."""
    formula = _as_formula(formula)
    if len(trace) == 0:
        raise ValueError("truth_values() needs a non-empty trace: LTLf is defined on non-empty finite traces")
    return _evaluate(formula, trace, 0)


def holds(formula: FormulaLike, trace: Trace, t: int = 0) -> bool:
    """Whether ``formula`` holds at step ``t`` of the finite ``trace`` (LTLf semantics).

    ``trace``: sequence of mappings atom name -> bool (truthiness is used), one per step; only steps from ``t`` on
    are read. Raises ``ValueError`` for an empty trace or ``t`` outside ``0 .. len(trace)-1``, and
    :class:`MissingAtomError` naming the atom and the step index when a step lacks an atom of the formula.
    """
    formula = _as_formula(formula)
    n = len(trace)
    if n == 0:
        raise ValueError("holds() needs a non-empty trace: LTLf is defined on non-empty finite traces")
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
        raise TypeError(f"t must be an int step index, got {t!r}")
    if not 0 <= t < n:
        raise ValueError(f"t={t} is outside the trace: valid steps are 0..{n - 1} (length {n})")
    return bool(_evaluate(formula, trace, int(t))[0])
