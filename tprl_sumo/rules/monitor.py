"""Online monitors that turn a stream of per-step labels into rule verdicts (for rewards and compliance).

Design after BARK (``bark/world/evaluation/ltl``): one monitor per rule and ego; a violation is counted at the
step where it becomes certain, and the monitor then restarts, so a safety rule such as
``G(!dense -> rightmost_lane)`` costs one violation per offending step. At episode end, ``finish()`` resolves a
still-pending obligation with LTLf semantics (the episode is the whole trace).

Two evaluation paths, chosen automatically:

* ``G(f)`` with ``f`` propositional (both paper rules): ``f`` is compiled to one generated Python function; a step
  is violated exactly when ``f`` is false at it (about 0.5 µs per step).
* ``G(f)`` with ``f`` in the past-time and bounded fragment (``Y``, ``O``, ``H``, ``S``, ``X``, ``F[a,b]``,
  ``G[a,b]``, ``U[a,b]``; no unbounded ``G``, ``F``, ``U`` inside): ``f`` is evaluated position by position by
  `rules.online.OnlineFormula` (O(1) amortised per operator); with future bounds the verdict of a position comes
  ``delay`` steps later (the formula's horizon), and ``finish()`` judges the last ``delay`` positions.
* any other formula of the unbounded language (``X``, ``G``, ``F``, ``U``): LTLf formula progression (Bacchus &
  Kabanza 1998, with the last-step distinction of LTLf) over simplified residual formulas; every (residual,
  labels) transition is memoised, so after warm-up a step is a tuple build plus one dict lookup (about 1 µs).

Other mixes (a past or bounded operator under an unbounded one other than the outermost ``G``) are rejected.
With ``robust=True`` the monitor also computes the robustness of ``f`` at each judged position (the first two
paths; docs/rules.md, "Robustness").

The exact verdict semantics are in docs/rules.md, "Online monitoring".
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from tprl_sumo.ltl import (
    FALSE,
    TRUE,
    And,
    Atom,
    Const,
    Finally,
    Formula,
    Globally,
    Iff,
    Implies,
    MissingAtomError,
    Next,
    Not,
    Or,
    Until,
    atoms,
    bounded_invariant_body,
    has_future_operators,
    is_propositional,
    monitorability_problem,
    parse,
)
from tprl_sumo.rules.online import DelayedFormula, OnlineFormula, PastFormula, pastify

__all__ = ["Verdict", "RuleMonitor", "PAPER_RULES"]

#: The paper's two rules (R1 keep right unless dense, R2 change lanes only with a safe gap ahead).
PAPER_RULES: dict[str, str] = {
    "R1": "G(!dense -> rightmost_lane)",
    "R2": "G(lane_change -> sd_front)",
}

#: Transitions memoised per formula before the table stops growing (a safety net for pathological formulas;
#: the paper's rules need 2-4 entries, typical liveness rules a few dozen).
MAX_TRANSITIONS = 1 << 16


class Verdict(enum.Enum):
    """What one monitor step (or ``finish()``) concludes about the current monitoring segment."""

    VIOLATED = "violated"  #: every continuation of the segment (and the segment itself) violates the rule
    SATISFIED = "satisfied"  #: every continuation of the segment (and the segment itself) satisfies the rule
    UNDECIDED = "undecided"  #: not certain yet; the outcome depends on future steps or on where the episode ends


# Module-level aliases: Enum member lookups through the class are measurably slower on the hot path.
_VIOLATED = Verdict.VIOLATED
_SATISFIED = Verdict.SATISFIED
_UNDECIDED = Verdict.UNDECIDED


# ----------------------------------------------------------------------------------------------------------------
# Compilation of propositional formulas
# ----------------------------------------------------------------------------------------------------------------


def _python_source(f: Formula, local: Mapping[str, str]) -> str:
    """Python expression with the truthiness of the propositional ``f``; atoms are the locals ``local[name]``."""
    if isinstance(f, Atom):
        return local[f.name]
    if isinstance(f, Const):
        return "True" if f.value else "False"
    if isinstance(f, Not):
        return f"(not {_python_source(f.arg, local)})"
    if isinstance(f, And):
        return f"({_python_source(f.left, local)} and {_python_source(f.right, local)})"
    if isinstance(f, Or):
        return f"({_python_source(f.left, local)} or {_python_source(f.right, local)})"
    if isinstance(f, Implies):
        return f"((not {_python_source(f.left, local)}) or {_python_source(f.right, local)})"
    if isinstance(f, Iff):
        return f"((not {_python_source(f.left, local)}) == (not {_python_source(f.right, local)}))"
    raise ValueError(f"not a propositional formula: {f}")


def _compile_predicate(f: Formula) -> Callable[[Mapping[str, Any]], Any]:
    """One generated function evaluating the propositional ``f`` on a labels mapping.

    Every atom is read first (so a missing label raises at every step, not only when short-circuiting reaches
    it), then one short-circuit expression over locals: no per-node Python calls.
    """
    names = sorted(atoms(f))
    local = {name: f"v{i}" for i, name in enumerate(names)}
    lines = ["def predicate(L):"]
    lines += [f"    {local[name]} = L[{name!r}]" for name in names]  # names are validated identifiers
    lines.append(f"    return {_python_source(f, local)}")
    namespace: dict[str, Any] = {}
    exec("\n".join(lines), {"__builtins__": {}}, namespace)  # generated from a validated AST
    return namespace["predicate"]


def _robust_source(f: Formula, local: Mapping[str, str]) -> str:
    """Python expression with the robustness (min/max semantics) of the propositional ``f`` over float locals."""
    if isinstance(f, Atom):
        return local[f.name]
    if isinstance(f, Const):
        return "INF" if f.value else "(-INF)"
    if isinstance(f, Not):
        return f"(-{_robust_source(f.arg, local)})"
    if isinstance(f, And):
        return f"min({_robust_source(f.left, local)}, {_robust_source(f.right, local)})"
    if isinstance(f, Or):
        return f"max({_robust_source(f.left, local)}, {_robust_source(f.right, local)})"
    if isinstance(f, Implies):
        return f"max(-{_robust_source(f.left, local)}, {_robust_source(f.right, local)})"
    if isinstance(f, Iff):
        a, b = _robust_source(f.left, local), _robust_source(f.right, local)
        return f"min(max(-{a}, {b}), max({a}, -{b}))"
    raise ValueError(f"not a propositional formula: {f}")


def _compile_robust(f: Formula) -> Callable[[Mapping[str, Any]], float]:
    """One generated function: the robustness of the propositional ``f`` on a mapping atom -> robustness."""
    names = sorted(atoms(f))
    local = {name: f"v{i}" for i, name in enumerate(names)}
    lines = ["def robustness(R):"]
    lines += [f"    {local[name]} = R[{name!r}]" for name in names]  # names are validated identifiers
    lines.append(f"    return {_robust_source(f, local)}")
    namespace: dict[str, Any] = {}
    exec("\n".join(lines), {"__builtins__": {}, "min": min, "max": max, "INF": math.inf}, namespace)
    return namespace["robustness"]


def _compile_key(names: tuple[str, ...]) -> Callable[[Mapping[str, Any]], tuple]:
    """One lambda reading the formula's atoms from a labels mapping into a tuple (the memo key)."""
    items = "".join(f"L[{name!r}], " for name in names)
    return eval(f"lambda L: ({items})", {"__builtins__": {}}, {})  # generated from validated names


# ----------------------------------------------------------------------------------------------------------------
# LTLf progression
# ----------------------------------------------------------------------------------------------------------------
#
# For a trace w of length n, a position i and its labels s = w[i]:
#   * accepts_last(phi, s) is the truth of phi at i when i is the LAST step (n-1);
#   * progress(phi, s) is a residual formula psi with: for i < n-1, w,i |= phi  iff  w,i+1 |= psi.
# Both follow the LTLf clauses directly (X is strong: false at the last step). Negation commutes with both, so no
# weak-next or release operators are needed. The builders below simplify so that residuals stay a finite set.


def _sort_key(f: Formula) -> str:
    return str(f)


def _flatten(kind: type[And] | type[Or], items: Iterable[Formula]) -> list[Formula]:
    out: list[Formula] = []
    stack = list(items)[::-1]
    while stack:
        item = stack.pop()
        if isinstance(item, kind):
            stack.append(item.right)
            stack.append(item.left)
        else:
            out.append(item)
    return out


def _conj(*items: Formula) -> Formula:
    """Simplified conjunction: flattened, without duplicates or ``true``, ``false`` if it contains f and !f."""
    parts: dict[Formula, None] = {}
    for item in _flatten(And, items):
        if item == FALSE:
            return FALSE
        if item != TRUE:
            parts[item] = None
    for item in parts:
        if Not(item) in parts:
            return FALSE
    if not parts:
        return TRUE
    ordered = sorted(parts, key=_sort_key)
    return functools.reduce(And, ordered)


def _disj(*items: Formula) -> Formula:
    """Simplified disjunction (dual of :func:`_conj`)."""
    parts: dict[Formula, None] = {}
    for item in _flatten(Or, items):
        if item == TRUE:
            return TRUE
        if item != FALSE:
            parts[item] = None
    for item in parts:
        if Not(item) in parts:
            return TRUE
    if not parts:
        return FALSE
    ordered = sorted(parts, key=_sort_key)
    return functools.reduce(Or, ordered)


def _neg(f: Formula) -> Formula:
    if isinstance(f, Const):
        return FALSE if f.value else TRUE
    if isinstance(f, Not):
        return f.arg
    return Not(f)


def _equiv(a: Formula, b: Formula) -> Formula:
    if isinstance(a, Const):
        return b if a.value else _neg(b)
    if isinstance(b, Const):
        return a if b.value else _neg(a)
    if a == b:
        return TRUE
    if a == _neg(b) or _neg(a) == b:
        return FALSE
    return Iff(*sorted((a, b), key=_sort_key))


def _progress(f: Formula, s: Mapping[str, bool], memo: dict[Formula, Formula]) -> Formula:
    """Residual of ``f`` after a step with labels ``s``, assuming another step follows."""
    hit = memo.get(f)
    if hit is not None:
        return hit
    if isinstance(f, Atom):
        out: Formula = TRUE if s[f.name] else FALSE
    elif isinstance(f, Const):
        out = f
    elif isinstance(f, Not):
        out = _neg(_progress(f.arg, s, memo))
    elif isinstance(f, And):
        out = _conj(_progress(f.left, s, memo), _progress(f.right, s, memo))
    elif isinstance(f, Or):
        out = _disj(_progress(f.left, s, memo), _progress(f.right, s, memo))
    elif isinstance(f, Implies):
        out = _disj(_neg(_progress(f.left, s, memo)), _progress(f.right, s, memo))
    elif isinstance(f, Iff):
        out = _equiv(_progress(f.left, s, memo), _progress(f.right, s, memo))
    elif isinstance(f, Next):
        out = f.arg
    elif isinstance(f, Globally):  # G f = f & (weak next) G f
        out = _conj(_progress(f.arg, s, memo), f)
    elif isinstance(f, Finally):  # F f = f | X F f
        out = _disj(_progress(f.arg, s, memo), f)
    elif isinstance(f, Until):  # f U g = g | (f & X(f U g))
        out = _disj(_progress(f.right, s, memo), _conj(_progress(f.left, s, memo), f))
    else:  # pragma: no cover
        raise TypeError(f"unknown formula node {f!r}")
    memo[f] = out
    return out


def _accepts_last(f: Formula, s: Mapping[str, bool]) -> bool:
    """Truth of ``f`` at a step with labels ``s`` that is the last step of the trace."""
    if isinstance(f, Atom):
        return bool(s[f.name])
    if isinstance(f, Const):
        return f.value
    if isinstance(f, Not):
        return not _accepts_last(f.arg, s)
    if isinstance(f, And):
        return _accepts_last(f.left, s) and _accepts_last(f.right, s)
    if isinstance(f, Or):
        return _accepts_last(f.left, s) or _accepts_last(f.right, s)
    if isinstance(f, Implies):
        return (not _accepts_last(f.left, s)) or _accepts_last(f.right, s)
    if isinstance(f, Iff):
        return _accepts_last(f.left, s) == _accepts_last(f.right, s)
    if isinstance(f, Next):
        return False  # strong next: there is no next step
    if isinstance(f, (Globally, Finally)):
        return _accepts_last(f.arg, s)
    if isinstance(f, Until):
        return _accepts_last(f.right, s)
    raise TypeError(f"unknown formula node {f!r}")  # pragma: no cover


class _Progressor:
    """Lazily built automaton of one rule: states are interned residual formulas, transitions are memoised.

    ``table[(state, key)] = (next_state, verdict, accepts_here)`` where ``key`` is the tuple of the rule's atom
    values, ``next_state`` already includes the restart to the rule after a decided verdict, and
    ``accepts_here`` says whether the segment would satisfy the rule if the episode ended at this step.
    Shared by all monitors of an equal formula (e.g. the same rule for every ego).
    """

    def __init__(self, formula: Formula) -> None:
        self.formula = formula
        self.atoms = tuple(sorted(atoms(formula)))
        self.key = _compile_key(self.atoms)
        self.states: list[Formula] = []
        self._ids: dict[Formula, int] = {}
        self.table: dict[tuple[int, tuple], tuple[int, Verdict, bool]] = {}
        self.root = self.intern(formula)

    def intern(self, f: Formula) -> int:
        state = self._ids.get(f)
        if state is None:
            state = self._ids[f] = len(self.states)
            self.states.append(f)
        return state

    def transition(self, state: int, key: tuple) -> tuple[int, Verdict, bool]:
        """Compute (and memoise) the step from residual ``state`` under the labels ``key``."""
        labels = {name: bool(value) for name, value in zip(self.atoms, key)}
        current = self.states[state]
        residual = _progress(current, labels, {})
        accepts = _accepts_last(current, labels)
        if residual == FALSE and not accepts:
            entry = (self.root, _VIOLATED, False)
        elif residual == TRUE and accepts:
            entry = (self.root, _SATISFIED, True)
        else:
            entry = (self.intern(residual), _UNDECIDED, accepts)
        if len(self.table) < MAX_TRANSITIONS:
            self.table[(state, key)] = entry
        return entry


@functools.lru_cache(maxsize=256)
def _progressor(formula: Formula) -> _Progressor:
    return _Progressor(formula)


def _invariant_body(f: Formula) -> Formula | None:
    """``g`` when ``f`` is ``G(g)`` with ``g`` propositional (the fast path), else None."""
    if isinstance(f, Globally) and is_propositional(f.arg):
        return f.arg
    return None


def _robust_evaluator(f: Formula, step_length: float) -> OnlineFormula | PastFormula | DelayedFormula:
    """The fastest online robustness of ``f``: generated code (past-time, or pastified future-bounded), else the
    stream pipeline (bounded until, bounded or lagged since)."""
    try:
        if not has_future_operators(f):
            return PastFormula(f, step_length, robust=True)
        if pastify(f, step_length) is not None:
            return DelayedFormula(f, step_length, robust=True)
    except ValueError:  # a since the generated robustness code does not cover
        pass
    return OnlineFormula(f, step_length, robust=True)


def _nodes(f: Formula) -> list[Formula]:
    out, stack = [], [f]
    while stack:
        node = stack.pop()
        out.append(node)
        for name in ("arg", "left", "right"):
            child = getattr(node, name, None)
            if isinstance(child, Formula):
                stack.append(child)
    return out


def _has_time_bounds(f: Formula) -> bool:
    return any(hasattr(node, "lo") for node in _nodes(f))


# ----------------------------------------------------------------------------------------------------------------
# Monitor
# ----------------------------------------------------------------------------------------------------------------


class RuleMonitor:
    """Online monitor of one rule for one ego, stepped once per simulation step.

    ``step(labels)`` returns a :class:`Verdict` for the current *segment* (the steps since the last restart):
    ``VIOLATED`` / ``SATISFIED`` when every continuation of the segment violates / satisfies the rule. After a
    decided verdict the monitor restarts, so the next step opens a new segment. ``finish()`` resolves the last
    segment as if the episode ended at the last step. A step *holds* unless a violation is counted at it (by
    ``step`` or by ``finish``); ``compliance`` is the fraction of holding steps. For ``G(f)`` with propositional
    ``f`` that is exactly the fraction of steps at which ``f`` is true.

    ``weight``: reward scale of one violation (the reward is minus the weight per violated step).
    ``fast_path=False`` forces formula progression even for ``G(f)`` (for tests and benchmarks).
    ``step_length`` [s]: time between steps, needed when the rule has time bounds (``F[0,5]``, ``O[0,2]``).
    ``robust``: also compute the robustness of ``f`` for ``G(f)`` rules (``step(labels, robustness)``,
    ``last_robustness``); NaN for rules outside that fragment.

    For ``G(f)`` with ``f`` past-time or bounded, ``delay`` is the number of steps a position's verdict lags
    (the future horizon of ``f``; 0 for past-time rules): the verdict returned by step k judges position
    ``k - delay``, and ``violation_steps`` lists the judged positions. Every other path has ``delay`` 0.
    """

    __slots__ = (
        "formula",
        "name",
        "weight",
        "atoms",
        "steps",
        "violations",
        "satisfactions",
        "holding_steps",
        "violation_steps",
        "segment_start",
        "last_verdict",
        "_fast",
        "_pred",
        "_prog",
        "_key",
        "_table",
        "_state",
        "_accepts",
        "_final",
        "delay",
        "step_length",
        "robust",
        "last_robustness",
        "_circuit",
        "_rcircuit",
        "_rpred",
        "tail_robustness",
    )

    def __init__(
        self,
        formula: Formula | str,
        name: str | None = None,
        weight: float = 1.0,
        *,
        known_atoms: Iterable[str] | None = None,
        fast_path: bool = True,
        step_length: float | None = None,
        robust: bool = False,
    ) -> None:
        if isinstance(formula, str):
            formula = parse(formula, known_atoms)
        elif not isinstance(formula, Formula):
            raise TypeError(f"RuleMonitor needs a Formula or a formula text, got {type(formula).__name__}")
        elif known_atoms is not None:
            parse(str(formula), known_atoms)  # same FormulaError (column in the printed text) as for a text rule
        weight = float(weight)
        if not math.isfinite(weight):
            raise ValueError(f"weight must be a finite number, got {weight!r}")
        self.formula: Formula = formula
        self.name: str = name if name is not None else str(formula)
        self.weight: float = weight
        #: Atoms the labels mapping must provide at every step (sorted).
        self.atoms: tuple[str, ...] = tuple(sorted(atoms(formula)))
        if step_length is None and _has_time_bounds(formula):
            raise ValueError(f"rule {self.name!r} has time bounds: give step_length [s] to count them in steps")
        if step_length is not None and not (math.isfinite(step_length) and step_length > 0.0):
            raise ValueError(f"step_length must be a finite number > 0 [s], got {step_length!r}")
        problem = monitorability_problem(formula)
        if problem is not None:
            raise ValueError(f"rule {self.name!r}: {problem}")
        self._fast = fast_path
        self.step_length: float = 1.0 if step_length is None else float(step_length)
        self.robust: bool = bool(robust)
        self._compile()
        self.reset()

    def _compile(self) -> None:
        body = _invariant_body(self.formula) if self._fast else None
        self._pred = None if body is None else _compile_predicate(body)
        self._rpred = _compile_robust(body) if (body is not None and self.robust) else None
        bounded = bounded_invariant_body(self.formula)
        self._circuit: OnlineFormula | PastFormula | DelayedFormula | None
        if bounded is None:
            self._circuit = None
        elif not has_future_operators(bounded):  # past-time: one generated function per step
            self._circuit = PastFormula(bounded, self.step_length)
        elif pastify(bounded, self.step_length) is not None:  # future-bounded: the same, delayed (pastified)
            self._circuit = DelayedFormula(bounded, self.step_length)
        else:  # with a bounded until: the stream pipeline
            self._circuit = OnlineFormula(bounded, self.step_length)
        self._rcircuit = None if bounded is None or not self.robust else _robust_evaluator(bounded, self.step_length)
        #: [steps] how far behind the newest step a position is judged (G(f) with future-bounded f)
        self.delay: int = 0 if self._circuit is None else self._circuit.delay
        if self._circuit is None:
            self._prog = _progressor(self.formula)
        else:  # the progressor is not used; an automaton of `G true` keeps `residual` and pickling uniform
            self._prog = _progressor(Globally(TRUE))
        self._key = self._prog.key
        self._table = self._prog.table

    # -- episode interface ---------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Start a new episode: counters to zero, monitoring from the rule itself."""
        self.steps = 0  #: steps seen since reset()
        self.violations = 0  #: violations counted (by step() and finish())
        self.satisfactions = 0  #: segments that ended SATISFIED (by step() and finish())
        self.holding_steps = 0  #: steps at which no violation was counted
        self.violation_steps: list[int] = []  #: 0-based step indices (since reset) of the counted violations
        self.segment_start = 0  #: step index where the current segment began
        self.last_verdict: Verdict | None = None  #: verdict of the most recent step() or finish()
        self._state = self._prog.root
        self._accepts = True
        self._final: Verdict | None = None
        #: robustness of the rule's body at the position judged by the last step (NaN: none, or not robust)
        self.last_robustness: float = math.nan
        #: robustness of the positions judged by finish() (the last ``delay`` ones; robust monitors)
        self.tail_robustness: list[float] = []
        if self._circuit is not None:
            self._circuit.reset()
        if self._rcircuit is not None:
            self._rcircuit.reset()

    def step(self, labels: Mapping[str, Any], robustness: Mapping[str, float] | None = None) -> Verdict:
        """Advance by one simulation step; ``labels`` maps (at least) every atom of the rule to a bool.

        ``robustness`` (monitors built with ``robust=True``): the atoms' robustness values at this step.
        """
        if self._final is not None:
            raise RuntimeError(f"rule {self.name!r}: step() after finish(); call reset() to start a new episode")
        k = self.steps
        if self.robust:
            self._step_robustness(labels, robustness, k)
        pred = self._pred
        if pred is not None:  # G(f), f propositional: violated exactly when f is false
            try:
                ok = pred(labels)
            except KeyError:
                raise self._missing(labels, k) from None
            self.steps = k + 1
            if ok:
                self.holding_steps += 1
                self.last_verdict = _UNDECIDED
                return _UNDECIDED
            self.violations += 1
            self.violation_steps.append(k)
            self.segment_start = k + 1
            self.last_verdict = _VIOLATED
            return _VIOLATED
        circuit = self._circuit
        if circuit is not None:  # G(f), f past-time / bounded: judge position k - delay
            try:
                value = circuit.push(labels)
            except KeyError:
                raise self._missing(labels, k) from None
            self.steps = k + 1
            if value is None or value:
                self.holding_steps += 1
                self.last_verdict = _UNDECIDED
                return _UNDECIDED
            self.violations += 1
            self.violation_steps.append(k - self.delay)
            self.segment_start = k + 1
            self.last_verdict = _VIOLATED
            return _VIOLATED
        try:
            key = self._key(labels)
        except KeyError:
            raise self._missing(labels, k) from None
        entry = self._table.get((self._state, key))
        if entry is None:
            entry = self._prog.transition(self._state, key)
        self._state, verdict, self._accepts = entry
        self.steps = k + 1
        self.last_verdict = verdict
        if verdict is _UNDECIDED:
            self.holding_steps += 1
        elif verdict is _VIOLATED:
            self.violations += 1
            self.violation_steps.append(k)
            self.segment_start = k + 1
        else:
            self.holding_steps += 1
            self.satisfactions += 1
            self.segment_start = k + 1
        return verdict

    def finish(self) -> Verdict:
        """Resolve the last segment at episode end (LTLf: the episode is the whole trace); idempotent.

        If the last step already decided (its segment is closed), that verdict is returned and nothing is counted
        again. Otherwise the pending segment is SATISFIED or VIOLATED as ``holds(rule, segment)`` says; a
        violation is counted at the last step, which then no longer holds.
        """
        if self._final is not None:
            return self._final
        if self.steps == 0:
            raise ValueError(
                f"rule {self.name!r}: finish() without any step since reset(); LTLf traces are non-empty"
            )
        verdict = self.last_verdict
        assert verdict is not None  # set by every step()
        if self._circuit is not None:
            # the last `delay` positions, their windows cut at the episode's end
            tail = self._circuit.flush()
            if self._rcircuit is not None:
                self.tail_robustness = [float(x) for x in self._rcircuit.flush()]
                if self.tail_robustness:
                    self.last_robustness = self.tail_robustness[-1]
            first = self.steps - len(tail)
            failed = [first + i for i, ok in enumerate(tail) if not ok]
            if failed:
                self.violations += len(failed)
                self.violation_steps.extend(failed)
                self.holding_steps -= len(failed)
                verdict = _VIOLATED
            elif verdict is _UNDECIDED:
                verdict = _SATISFIED
                self.satisfactions += 1
        elif verdict is _UNDECIDED:
            if self._pred is not None or self._accepts:
                verdict = _SATISFIED
                self.satisfactions += 1
            else:
                verdict = _VIOLATED
                self.violations += 1
                self.violation_steps.append(self.steps - 1)
                self.holding_steps -= 1
        self._final = verdict
        self.last_verdict = verdict
        return verdict

    def _step_robustness(self, labels: Mapping[str, Any], robustness: Mapping[str, float] | None, k: int) -> None:
        """Robustness of the body at the judged position (before the Boolean step, so both see the same step)."""
        if robustness is None:
            raise ValueError(f"rule {self.name!r} is monitored with robust=True: step() needs the robustness values")
        try:
            if self._rpred is not None:
                self.last_robustness = float(self._rpred(robustness))
            elif self._rcircuit is not None:
                value = self._rcircuit.push(robustness)
                self.last_robustness = math.nan if value is None else float(value)
        except KeyError:
            raise self._missing(robustness, k) from None

    # -- derived quantities ----------------------------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        """True after finish() until the next reset()."""
        return self._final is not None

    @property
    def compliance(self) -> float:
        """Fraction of steps that hold (NaN before the first step)."""
        return self.holding_steps / self.steps if self.steps else math.nan

    @property
    def uses_fast_path(self) -> bool:
        """True when the rule is ``G(f)`` with propositional f and is evaluated by one compiled predicate."""
        return self._pred is not None

    @property
    def residual(self) -> Formula:
        """What the current segment still has to satisfy from the next step on (the rule right after a restart)."""
        if self._pred is not None or self._circuit is not None:
            return self.formula
        return self._prog.states[self._state]

    def _missing(self, labels: Mapping[str, Any], k: int) -> MissingAtomError:
        absent = [a for a in self.atoms if a not in labels]
        atom = absent[0] if absent else "?"
        return MissingAtomError(atom, k, f"for rule {self.name!r} (needs {', '.join(self.atoms)})")

    def __repr__(self) -> str:
        return (
            f"RuleMonitor({str(self.formula)!r}, name={self.name!r}, weight={self.weight}, steps={self.steps}, "
            f"violations={self.violations})"
        )

    # -- pickling / copying: compiled lambdas are rebuilt, residuals travel as formulas ----------------------------

    def __getstate__(self) -> dict[str, Any]:
        state = {name: getattr(self, name) for name in self.__slots__ if not name.startswith("_")}
        state["violation_steps"] = list(self.violation_steps)
        state["_fast"] = self._fast
        state["_circuits"] = (self._circuit, self._rcircuit)  # their windows travel as they are
        state["_residual"] = self._prog.states[self._state]
        state["_accepts"] = self._accepts
        state["_final"] = self._final
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        residual = state.pop("_residual")
        circuits = state.pop("_circuits")
        for name, value in state.items():
            object.__setattr__(self, name, value)
        self._compile()
        self._circuit, self._rcircuit = circuits
        self._state = self._prog.intern(residual)
