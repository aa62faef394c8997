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
    until   := unary (('U' | 'S') bounds? until)?  right-associative
    unary   := ('!' | 'X' | 'Y') unary | ('G' | 'F' | 'O' | 'H') bounds? unary | primary
    bounds  := '[' NUMBER ',' NUMBER ']'         seconds of simulated time, 0 <= a <= b
    primary := ATOM | 'true' | 'false' | '(' formula ')'

Bounded operators (``G[a,b]``, ``F[a,b]``, ``U[a,b]``) and the past-time operators (``Y`` previous, ``O`` once,
``H`` historically, ``S`` since; bounded or not) count time in seconds; evaluation converts a bound to steps with
the trace's step length (docs/rules.md, "Time bounds and past-time operators"). Robustness (quantitative
semantics) over real-valued atom signals is the standard min/max semantics: :func:`robustness`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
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
    "Previous",
    "Once",
    "Historically",
    "Since",
    "BoundedGlobally",
    "BoundedFinally",
    "BoundedUntil",
    "step_window",
    "FormulaError",
    "MissingAtomError",
    "parse",
    "holds",
    "truth_values",
    "robustness",
    "robustness_values",
    "atoms",
    "has_future_operators",
    "has_past_operators",
    "has_unbounded_future",
    "future_horizon",
    "is_propositional",
    "uses_only_unbounded_language",
    "bounded_invariant_body",
    "monitorability_problem",
]

#: Atomic propositions the label functions compute for every ego (see docs/rules.md, "Labels"). Scenario
#: validation parses rules with ``known_atoms=KNOWN_ATOMS`` so that a typo is an error, not a silently-false atom.
KNOWN_ATOMS: frozenset[str] = frozenset(
    {
        "dense", "right", "left", "in_front", "behind", "sd_front", "sd_rear", "lane_change", "rightmost_lane",
        "speed_limit_ok", "braking_hard", "faster_than_left",
    }
)

#: Deepest allowed nesting (operators and parentheses). Keeps every recursive pass (printing, equality, hashing,
#: progression) far below Python's recursion limit; real traffic rules nest a handful of levels.
MAX_NESTING = 100

_KEYWORDS = {"true", "false", "X", "G", "F", "U", "Y", "O", "H", "S"}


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


@_node
class Previous(_Unary):
    """``Y arg``: arg held at the previous step, which must exist (false at the first step)."""

    arg: Formula
    _hash: int = field(init=False, repr=False, compare=False)


def _float_bounds(node: Formula) -> None:
    """Store integer bounds as floats (``Once(a, 0, 5)`` == ``Once(a, 0.0, 5.0)``, as the parser builds it)."""
    for name in ("lo", "hi"):
        value = getattr(node, name)
        if isinstance(value, int) and not isinstance(value, bool):
            object.__setattr__(node, name, float(value))


def _check_bounds(owner: str, lo: object, hi: object, *, finite: bool) -> None:
    for name, value in (("lo", lo), ("hi", hi)):
        if isinstance(value, bool) or not isinstance(value, float):
            raise TypeError(f"{owner} bound {name} must be a float [s], got {value!r}")
    assert isinstance(lo, float) and isinstance(hi, float)
    if not (math.isfinite(lo) and lo >= 0.0):
        raise ValueError(f"{owner} lower bound must be a finite number >= 0 [s], got {lo!r}")
    if finite and not math.isfinite(hi):
        raise ValueError(f"{owner} upper bound must be finite [s], got {hi!r}")
    if math.isnan(hi) or hi < lo:
        raise ValueError(f"{owner} bounds need lo <= hi [s], got [{lo!r}, {hi!r}]")


class _BoundedUnary(Formula):
    """An operator over a time window [lo, hi] [s] of one operand (``hi`` = inf: unbounded past)."""

    __slots__ = ()
    arg: Formula  # fields of each subclass
    lo: float
    hi: float
    _finite: ClassVar[bool] = True

    def __post_init__(self) -> None:
        _check_child(type(self).__name__, self.arg)
        _float_bounds(self)
        _check_bounds(type(self).__name__, self.lo, self.hi, finite=self._finite)
        _seal(self, self.arg, self.lo, self.hi)


class _BoundedBinary(Formula):
    """A binary operator over a time window [lo, hi] [s] (``hi`` = inf: unbounded past)."""

    __slots__ = ()
    left: Formula  # fields of each subclass
    right: Formula
    lo: float
    hi: float
    _finite: ClassVar[bool] = True

    def __post_init__(self) -> None:
        _check_child(type(self).__name__, self.left)
        _check_child(type(self).__name__, self.right)
        _float_bounds(self)
        _check_bounds(type(self).__name__, self.lo, self.hi, finite=self._finite)
        _seal(self, self.left, self.right, self.lo, self.hi)


@_node
class BoundedGlobally(_BoundedUnary):
    """``G[lo,hi] arg``: arg holds at every step j with lo <= t_j - t_now <= hi [s] (true if there is none)."""

    arg: Formula
    lo: float
    hi: float
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class BoundedFinally(_BoundedUnary):
    """``F[lo,hi] arg``: arg holds at some step j with lo <= t_j - t_now <= hi [s] (false if there is none)."""

    arg: Formula
    lo: float
    hi: float
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class BoundedUntil(_BoundedBinary):
    """``left U[lo,hi] right``: right at some step j with lo <= t_j - t_now <= hi [s], left at every step before j."""

    left: Formula
    right: Formula
    lo: float
    hi: float
    _hash: int = field(init=False, repr=False, compare=False)


@_node
class Once(_BoundedUnary):
    """``O[lo,hi] arg`` (``O arg``: [0, inf)): arg held at some step j with lo <= t_now - t_j <= hi [s]."""

    arg: Formula
    lo: float = 0.0
    hi: float = math.inf
    _hash: int = field(init=False, repr=False, compare=False)
    _finite: ClassVar[bool] = False


@_node
class Historically(_BoundedUnary):
    """``H[lo,hi] arg`` (``H arg``: [0, inf)): arg held at every step j with lo <= t_now - t_j <= hi [s]."""

    arg: Formula
    lo: float = 0.0
    hi: float = math.inf
    _hash: int = field(init=False, repr=False, compare=False)
    _finite: ClassVar[bool] = False


@_node
class Since(_BoundedBinary):
    """``left S[lo,hi] right``: right held at a step j with lo <= t_now - t_j <= hi [s], left at every step after j."""

    left: Formula
    right: Formula
    lo: float = 0.0
    hi: float = math.inf
    _hash: int = field(init=False, repr=False, compare=False)
    _finite: ClassVar[bool] = False


TRUE = Const(True)
FALSE = Const(False)

_UNARY_TYPES = (Not, Next, Globally, Finally, Previous)
_BINARY_TYPES = (And, Or, Implies, Iff, Until)
_BOUNDED_UNARY_TYPES = (BoundedGlobally, BoundedFinally, Once, Historically)
_BOUNDED_BINARY_TYPES = (BoundedUntil, Since)
_FUTURE_TYPES = (Next, Globally, Finally, Until, BoundedGlobally, BoundedFinally, BoundedUntil)
_UNBOUNDED_FUTURE_TYPES = (Globally, Finally, Until)
_PAST_TYPES = (Previous, Once, Historically, Since)
_TEMPORAL_TYPES = _FUTURE_TYPES + _PAST_TYPES
_NEW_TYPES = (Previous, *_BOUNDED_UNARY_TYPES, *_BOUNDED_BINARY_TYPES)  # evaluated by the real-valued path


def _children(f: Formula) -> tuple[Formula, ...]:
    if isinstance(f, (_UNARY_TYPES, _BOUNDED_UNARY_TYPES)):
        return (f.arg,)
    if isinstance(f, (_BINARY_TYPES, _BOUNDED_BINARY_TYPES)):
        return (f.left, f.right)
    return ()


def step_window(lo: float, hi: float, step_length: float) -> tuple[int, float]:
    """A time window [lo, hi] [s] as whole steps (k_lo, k_hi): the steps k with lo <= k * step_length <= hi.

    A tolerance of 1e-9 steps absorbs decimal rounding (0.3 s / 0.02 s is 15 steps, not 14.999...). ``k_hi`` is
    ``inf`` for an unbounded window; the window is empty when ``k_hi < k_lo`` (e.g. [0.01, 0.015] at 0.02 s).
    """
    if not (step_length > 0.0 and math.isfinite(step_length)):
        raise ValueError(f"step_length must be a finite number > 0 [s], got {step_length!r}")
    k_lo = math.ceil(lo / step_length - 1e-9)
    k_hi = math.inf if math.isinf(hi) else float(math.floor(hi / step_length + 1e-9))
    return max(k_lo, 0), k_hi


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
    """True when ``formula`` contains ``X``, ``G``, ``F`` or ``U`` (bounded or not): it looks at later steps."""
    return any(isinstance(node, _FUTURE_TYPES) for node in _walk(formula))


def has_past_operators(formula: Formula) -> bool:
    """True when ``formula`` contains ``Y``, ``O``, ``H`` or ``S``: it looks at earlier steps."""
    return any(isinstance(node, _PAST_TYPES) for node in _walk(formula))


def has_unbounded_future(formula: Formula) -> bool:
    """True when ``formula`` contains an unbounded ``G``, ``F`` or ``U`` (its truth may wait for the trace's end)."""
    return any(isinstance(node, _UNBOUNDED_FUTURE_TYPES) for node in _walk(formula))


def future_horizon(formula: Formula, step_length: float) -> int:
    """How many steps ahead of now the truth of ``formula`` can depend on (``X``: 1, ``F[a,b]``: b) [steps].

    A window that holds no step (e.g. [0.01, 0.015] at 0.02 s) makes its operator a constant, with no horizon.

    The delay of an online monitor of a formula without unbounded future operators (ValueError otherwise).
    """
    if has_unbounded_future(formula):
        raise ValueError(f"{formula} has an unbounded future operator: no finite horizon")
    memo: dict[Formula, int] = {}
    for node in _postorder(formula):
        kids = max((memo[c] for c in _children(node)), default=0)
        if isinstance(node, Next):
            kids += 1
        elif isinstance(node, (*_BOUNDED_UNARY_TYPES, *_BOUNDED_BINARY_TYPES)):
            k_lo, k_hi = step_window(node.lo, node.hi, step_length)
            if k_hi < k_lo:
                kids = 0  # a window without a step is a constant
            elif isinstance(node, (BoundedGlobally, BoundedFinally, BoundedUntil)):
                kids += int(k_hi)
        memo[node] = kids
    return memo[formula]


def _postorder(f: Formula) -> list[Formula]:
    """Distinct nodes of ``f``, children before parents (iterative)."""
    seen: set[Formula] = set()
    out: list[Formula] = []
    stack: list[tuple[Formula, bool]] = [(f, False)]
    while stack:
        node, expanded = stack.pop()
        if node in seen:
            continue
        if not expanded:
            stack.append((node, True))
            stack.extend((child, False) for child in _children(node))
            continue
        seen.add(node)
        out.append(node)
    return out


def uses_only_unbounded_language(formula: Formula) -> bool:
    """True when ``formula`` has no past-time or time-bounded operator (the language before time bounds)."""
    return not any(isinstance(node, _NEW_TYPES) for node in _walk(formula))


def bounded_invariant_body(formula: Formula) -> Formula | None:
    """``f`` when ``formula`` is ``G(f)`` with ``f`` in the past-time and bounded fragment and using a past-time
    or time-bounded operator (what the online monitor evaluates position by position), else None."""
    if (
        isinstance(formula, Globally)
        and not has_unbounded_future(formula.arg)
        and not uses_only_unbounded_language(formula.arg)
    ):
        return formula.arg
    return None


def monitorability_problem(formula: Formula) -> str | None:
    """Why the online monitor cannot take ``formula`` (None when it can; docs/rules.md, "Online monitoring").

    The monitor takes every formula of the unbounded language (X, G, F, U) and ``G(f)`` with ``f`` past-time /
    bounded; other mixes of past-time or bounded operators with unbounded ones are rejected.
    """
    if uses_only_unbounded_language(formula) or bounded_invariant_body(formula) is not None:
        return None
    return (
        f"{formula} mixes past-time or time-bounded operators with unbounded G, F, U; a rule with Y, O, H, S or "
        "time bounds must be G(f) with no unbounded G, F, U inside f (e.g. G(lane_change -> F[0,5] rightmost_lane))"
    )


def is_propositional(formula: Formula) -> bool:
    """True when ``formula`` has no temporal operator: its truth at a step depends on that step's labels only."""
    return not any(isinstance(node, _TEMPORAL_TYPES) for node in _walk(formula))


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
_BINARY_SYNTAX[BoundedUntil] = ("U", 5, True)
_BINARY_SYNTAX[Since] = ("S", 5, True)
_UNARY_KEYWORD = {
    Not: "!", Next: "X", Globally: "G", Finally: "F", Previous: "Y",
    BoundedGlobally: "G", BoundedFinally: "F", Once: "O", Historically: "H",
}
_UNARY_PREC = 6


def _number(x: float) -> str:
    """Shortest text of a bound that reads back as the same float."""
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _bounds_text(f: Formula) -> str:
    lo, hi = f.lo, f.hi  # type: ignore[attr-defined]
    if isinstance(f, _PAST_TYPES) and lo == 0.0 and math.isinf(hi):
        return ""  # the unbounded past operator
    return f"[{_number(lo)},{_number(hi)}]"


def _prec(f: Formula) -> int:
    syntax = _BINARY_SYNTAX.get(type(f))
    if syntax is not None:
        return syntax[1]
    return _UNARY_PREC if isinstance(f, (_UNARY_TYPES, _BOUNDED_UNARY_TYPES)) else 7


def _format(f: Formula) -> str:
    """Text with the fewest parentheses that still parses back to exactly ``f``."""
    if isinstance(f, Atom):
        return f.name
    if isinstance(f, Const):
        return "true" if f.value else "false"
    if isinstance(f, (_UNARY_TYPES, _BOUNDED_UNARY_TYPES)):
        inner = _format(f.arg)
        keyword = _UNARY_KEYWORD[type(f)]
        if isinstance(f, _BOUNDED_UNARY_TYPES):
            keyword += _bounds_text(f)
        if _prec(f.arg) < _UNARY_PREC:
            return f"{keyword}({inner})"
        # A letter operator needs a space or `X a` would read as the atom `Xa`.
        return f"{keyword}{inner}" if keyword == "!" else f"{keyword} {inner}"
    op, prec, right_assoc = _BINARY_SYNTAX[type(f)]
    assert isinstance(f, (_Binary, _BoundedBinary))
    if isinstance(f, _BoundedBinary):
        op += _bounds_text(f)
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
    ("[", "LBRACK"),
    ("]", "RBRACK"),
    (",", "COMMA"),
)
_WORDS = {
    "true": "TRUE", "false": "FALSE", "X": "X", "G": "G", "F": "F", "U": "U", "Y": "Y", "O": "O", "H": "H", "S": "S",
}
_DIGITS = frozenset("0123456789")
_IDENT_START = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_")
_IDENT_CHARS = _IDENT_START | frozenset("0123456789")
_BAD_HINTS = {
    "-": " (did you mean '->'?)",
    "<": " (did you mean '<->'?)",
    "=": " (did you mean '->' or '<->'?)",
}


def _is_identifier(name: str) -> bool:
    return bool(name) and name[0] in _IDENT_START and all(c in _IDENT_CHARS for c in name)


def _number_end(text: str, i: int) -> int:
    """End of the decimal number starting at ``i``: digits, an optional fraction and exponent (``1.5``, ``2e-1``)."""
    n = len(text)
    j = i
    while j < n and text[j] in _DIGITS:
        j += 1
    if j < n and text[j] == ".":
        j += 1
        while j < n and text[j] in _DIGITS:
            j += 1
    if j < n and text[j] in "eE":
        k = j + 1
        if k < n and text[k] in "+-":
            k += 1
        if k < n and text[k] in _DIGITS:
            j = k
            while j < n and text[j] in _DIGITS:
                j += 1
    return j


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
        # numbers only as time bounds (after '[' or ','): elsewhere a digit stays an invalid character
        if (c in _DIGITS or c == ".") and tokens and tokens[-1].kind in ("LBRACK", "COMMA"):
            j = _number_end(text, i)
            tokens.append(_Tok("NUM", text[i:j], i + 1))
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

_UNARY_NODES: dict[str, Callable[[Formula], Formula]] = {
    "NOT": Not, "X": Next, "G": Globally, "F": Finally, "Y": Previous, "O": Once, "H": Historically,
}
# operators that take an optional [a, b] window: token kind -> node built with (operand(s), lo, hi)
_BOUNDED_NODES: dict[str, Callable[..., Formula]] = {
    "G": BoundedGlobally, "F": BoundedFinally, "U": BoundedUntil, "O": Once, "H": Historically, "S": Since,
}
# token kind -> (precedence, right-associative, node type); precedences match _BINARY_SYNTAX.
_BINARY_TOKENS: dict[str, tuple[int, bool, Callable[[Formula, Formula], Formula]]] = {
    "IFF": (1, False, Iff),
    "IMPLIES": (2, True, Implies),
    "OR": (3, False, Or),
    "AND": (4, False, And),
    "U": (5, True, Until),
    "S": (5, True, Since),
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
            bounds = self.bounds(tok)
            right = self.expr(prec if right_assoc else prec + 1)
            left = node(left, right) if bounds is None else _BOUNDED_NODES[tok.kind](left, right, *bounds)
        self.depth -= 1
        return left

    def unary(self) -> Formula:
        tok = self.peek()
        node = _UNARY_NODES.get(tok.kind)
        if node is None:
            return self.primary()
        self.enter(tok)
        self.pos += 1
        bounds = self.bounds(tok)
        operand = self.unary()
        result = node(operand) if bounds is None else _BOUNDED_NODES[tok.kind](operand, *bounds)
        self.depth -= 1
        return result

    def bounds(self, op: _Tok) -> tuple[float, float] | None:
        """The optional ``[a, b]`` window [s] right after ``op`` (None when there is none)."""
        open_ = self.peek()
        if open_.kind != "LBRACK":
            return None
        if op.kind not in _BOUNDED_NODES:
            raise self.fail(open_, _EXPECT_OPERAND, f" ({op.text!r} takes no time bounds)")
        self.pos += 1
        values: list[float] = []
        for closer, what in (("COMMA", "','"), ("RBRACK", "']'")):
            tok = self.peek()
            if tok.kind != "NUM":
                raise self.fail(tok, "a number of seconds (a bound such as 0, 2.5)")
            value = float(tok.text)
            if not math.isfinite(value):
                raise self.fail(tok, "a finite number of seconds")
            values.append(value)
            self.pos += 1
            sep = self.peek()
            if sep.kind != closer:
                raise self.fail(sep, what, f" (bounds are written {op.text}[a,b])")
            self.pos += 1
        lo, hi = values
        if hi < lo:
            message = f"column {open_.column}: time bounds [a,b] of {op.text!r} need a <= b (got [{lo:g}, {hi:g}])"
            raise FormulaError(message, open_.column, "bounds with a <= b", f"[{lo:g}, {hi:g}]", self.text)
        return lo, hi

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
    if previous.kind == "ATOM" and len(previous.text) > 1 and set(previous.text) <= set("XGFUYOHS"):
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
        elif isinstance(node, _BOUNDED_UNARY_TYPES):
            op = (type(node).__name__, index[node.arg], (node.lo, node.hi))
        elif isinstance(node, _BOUNDED_BINARY_TYPES):
            op = (type(node).__name__, (index[node.left], index[node.right]), (node.lo, node.hi))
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


_NEG_INF = -math.inf
_POS_INF = math.inf


def _shift_back(x: np.ndarray, k: int, fill: float) -> np.ndarray:
    """y[i] = x[i - k] (``fill`` before the start): a signal delayed by k steps."""
    n = len(x)
    y = np.full(n, fill)
    if k < n:
        y[k:] = x[: n - k]
    return y


def _window_past(x: np.ndarray, k_lo: int, k_hi: float, pick: Callable, empty: float) -> np.ndarray:
    """y[t] = pick over x[j], j in [t - k_hi, t - k_lo] and j >= 0 (``empty`` when there is no such j)."""
    n = len(x)
    if math.isinf(k_hi):
        acc = np.maximum.accumulate(x) if pick is np.maximum else np.minimum.accumulate(x)
        return _shift_back(acc, k_lo, empty)
    y = np.full(n, empty)
    for k in range(k_lo, min(int(k_hi), n - 1) + 1):
        y[k:] = pick(y[k:], x[: n - k])
    return y


def _window_future(x: np.ndarray, k_lo: int, k_hi: float, pick: Callable, empty: float) -> np.ndarray:
    """y[i] = pick over x[j], j in [i + k_lo, i + k_hi] and j <= n - 1 (``empty`` when there is no such j)."""
    n = len(x)
    y = np.full(n, empty)
    for k in range(k_lo, min(int(k_hi), n - 1) + 1):
        y[: n - k] = pick(y[: n - k], x[k:])
    return y


def _until(left: np.ndarray, right: np.ndarray, k_lo: int, k_hi: float) -> np.ndarray:
    """y[i] = max_{j in [i+k_lo, i+k_hi], j < n} min(right[j], min left[i..j-1]) (-inf when there is no j)."""
    n = len(left)
    y = np.full(n, _NEG_INF)
    if math.isinf(k_hi):  # the unbounded until: y[i] = max(right[i], min(left[i], y[i+1]))
        acc = _NEG_INF
        for i in range(n - 1, -1, -1):
            acc = max(float(right[i]), min(float(left[i]), acc))
            y[i] = acc
        return y
    prefix = np.full(n, _POS_INF)  # min left[i .. i+k-1]
    for k in range(0, min(int(k_hi), n - 1) + 1):
        if k >= k_lo:
            y[: n - k] = np.maximum(y[: n - k], np.minimum(right[k:], prefix[: n - k]))
        prefix[: n - k] = np.minimum(prefix[: n - k], left[k:])
    return y


def _since(left: np.ndarray, right: np.ndarray, k_lo: int, k_hi: float) -> np.ndarray:
    """y[t] = max_{j in [t-k_hi, t-k_lo], j >= 0} min(right[j], min left[j+1..t]) (-inf when there is no j)."""
    n = len(left)
    y = np.full(n, _NEG_INF)
    if math.isinf(k_hi):
        inner = np.empty(n)
        acc = _NEG_INF
        for t in range(n):  # (left S right)[t] = max(right[t], min(left[t], (left S right)[t-1]))
            acc = max(float(right[t]), min(float(left[t]), acc))
            inner[t] = acc
        # with k_lo > 0: min(H[0,k_lo-1] left, (left S right) k_lo steps ago)
        if k_lo == 0:
            return inner
        recent = _window_past(left, 0, float(k_lo - 1), np.minimum, _POS_INF)
        return np.minimum(recent, _shift_back(inner, k_lo, _NEG_INF))
    suffix = np.full(n, _POS_INF)  # min left[t-k+1 .. t]
    for k in range(0, min(int(k_hi), n - 1) + 1):
        if k >= k_lo:
            y[k:] = np.maximum(y[k:], np.minimum(right[: n - k], suffix[k:]))
        suffix[k:] = np.minimum(suffix[k:], left[: n - k])
    return y


def _evaluate_real(formula: Formula, trace: Trace, step_length: float, boolean: bool) -> np.ndarray:
    """Robustness of ``formula`` at every step of ``trace`` (min/max semantics, ``inf`` for empty windows).

    ``boolean``: atoms are truth values read as +1 / -1, so the result's sign is the Boolean semantics (the
    min/max semantics of +-1 signals is exactly the Boolean one); otherwise atoms are robustness numbers.
    """
    n = len(trace)
    v: list[np.ndarray] = []
    out: np.ndarray
    for op, x, y in _plan(formula):
        if op == "atom":
            try:
                if boolean:
                    out = np.fromiter((1.0 if trace[i][x] else -1.0 for i in range(n)), dtype=float, count=n)
                else:
                    out = np.fromiter((float(trace[i][x]) for i in range(n)), dtype=float, count=n)  # type: ignore[arg-type]
            except KeyError:
                missing = next(i for i in range(n) if x not in trace[i])
                raise MissingAtomError(x, missing, f"(the formula {str(formula)!r} needs it)") from None
        elif op == "const":
            out = np.full(n, _POS_INF if x else _NEG_INF)
        elif op == "Not":
            out = -v[x]
        elif op == "And":
            out = np.minimum(v[x], v[y])
        elif op == "Or":
            out = np.maximum(v[x], v[y])
        elif op == "Implies":
            out = np.maximum(-v[x], v[y])
        elif op == "Iff":
            out = np.minimum(np.maximum(-v[x], v[y]), np.maximum(v[x], -v[y]))
        elif op == "Next":
            out = _window_future(v[x], 1, 1.0, np.maximum, _NEG_INF)
        elif op == "Previous":
            out = _shift_back(v[x], 1, _NEG_INF)
        elif op == "Globally":
            out = np.minimum.accumulate(v[x][::-1])[::-1]
        elif op == "Finally":
            out = np.maximum.accumulate(v[x][::-1])[::-1]
        elif op == "Until":
            out = _until(v[x], v[y], 0, math.inf)
        else:
            k_lo, k_hi = step_window(y[0], y[1], step_length)
            if op == "BoundedGlobally":
                out = _window_future(v[x], k_lo, k_hi, np.minimum, _POS_INF)
            elif op == "BoundedFinally":
                out = _window_future(v[x], k_lo, k_hi, np.maximum, _NEG_INF)
            elif op == "Once":
                out = _window_past(v[x], k_lo, k_hi, np.maximum, _NEG_INF)
            elif op == "Historically":
                out = _window_past(v[x], k_lo, k_hi, np.minimum, _POS_INF)
            elif op == "BoundedUntil":
                out = _until(v[x[0]], v[x[1]], k_lo, k_hi)
            elif op == "Since":
                out = _since(v[x[0]], v[x[1]], k_lo, k_hi)
            else:  # pragma: no cover - _plan emits only the ops above
                raise AssertionError(op)
        v.append(out)
    return v[-1]


def _needs_real_path(formula: Formula) -> bool:
    return any(isinstance(node, _NEW_TYPES) for node in _walk(formula))


def _check_step(t: object, n: int) -> int:
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
        raise TypeError(f"t must be an int step index, got {t!r}")
    if not 0 <= t < n:
        raise ValueError(f"t={t} is outside the trace: valid steps are 0..{n - 1} (length {n})")
    return int(t)


def truth_values(formula: FormulaLike, trace: Trace, *, step_length: float = 1.0) -> np.ndarray:
    """Boolean array: element t is ``holds(formula, trace, t)`` for every step t (offline evaluation, replays).

    ``step_length`` [s]: time between trace steps, for the time bounds (default 1: bounds count steps).
    """
    formula = _as_formula(formula)
    if len(trace) == 0:
        raise ValueError("truth_values() needs a non-empty trace: LTLf is defined on non-empty finite traces")
    if _needs_real_path(formula):
        return _evaluate_real(formula, trace, step_length, True) > 0.0
    return _evaluate(formula, trace, 0)


def holds(formula: FormulaLike, trace: Trace, t: int = 0, *, step_length: float = 1.0) -> bool:
    """Whether ``formula`` holds at step ``t`` of the finite ``trace`` (LTLf semantics).

    ``trace``: sequence of mappings atom name -> bool (truthiness is used), one per step; only steps from ``t`` on
    are read (earlier ones too by past-time operators). ``step_length`` [s]: time between steps, for the time
    bounds (default 1: bounds count steps). Raises ``ValueError`` for an empty trace or ``t`` outside
    ``0 .. len(trace)-1``, and :class:`MissingAtomError` naming the atom and the step index when a step lacks an
    atom of the formula.
    """
    formula = _as_formula(formula)
    n = len(trace)
    if n == 0:
        raise ValueError("holds() needs a non-empty trace: LTLf is defined on non-empty finite traces")
    t = _check_step(t, n)
    if _needs_real_path(formula):
        return bool(_evaluate_real(formula, trace, step_length, True)[t] > 0.0)
    return bool(_evaluate(formula, trace, t)[0])


def robustness_values(formula: FormulaLike, trace: Trace, *, step_length: float = 1.0) -> np.ndarray:
    """Robustness of ``formula`` at every step of ``trace`` (float array; docs/rules.md, "Robustness").

    ``trace``: one mapping atom name -> robustness number per step (positive: the atom holds, negative: it fails,
    in the atom's SI unit). Standard min/max semantics: ``!`` negates, ``&`` / ``G`` / ``H`` take the minimum,
    ``|`` / ``F`` / ``O`` the maximum, ``U`` / ``S`` the max over witnesses of the min along the way; an empty
    window gives ``+inf`` (G, H) or ``-inf`` (F, O, U, S, X, Y), constants are ``+-inf``. A positive value implies
    that the formula holds on the Boolean trace of the signs, a negative one that it fails.
    """
    formula = _as_formula(formula)
    if len(trace) == 0:
        raise ValueError("robustness_values() needs a non-empty trace")
    return _evaluate_real(formula, trace, step_length, False)


def robustness(formula: FormulaLike, trace: Trace, t: int = 0, *, step_length: float = 1.0) -> float:
    """Robustness of ``formula`` at step ``t`` of ``trace`` (see :func:`robustness_values`)."""
    values = robustness_values(formula, trace, step_length=step_length)
    return float(values[_check_step(t, len(trace))])
