"""Time bounds, past-time operators and robustness: the library against a brute-force evaluator.

The reference below works on nested tuples and shares no code with tprl_sumo.ltl: each random formula (every
operator, nesting up to depth 4) is rendered to text, parsed by the library, and evaluated by both sides on
random traces, for the Boolean semantics (holds / truth_values), the robustness (min/max) semantics, the online
evaluation (rules.online) and the rule monitor. The RTAMT cross-check is at the end.
"""

from __future__ import annotations

import math
import pickle
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tprl_sumo.ltl import (
    FormulaError,
    Once,
    future_horizon,
    has_future_operators,
    holds,
    parse,
    robustness,
    robustness_values,
    truth_values,
)
from tprl_sumo.rules.monitor import RuleMonitor, Verdict
from tprl_sumo.rules.online import DelayedFormula, OnlineFormula, PastFormula, pastify

INF = math.inf
ATOMS = ("a", "b")
UNARY = ("not", "X", "Y", "G", "F", "O", "H")
BOUNDED_UNARY = ("G[]", "F[]", "O[]", "H[]")
BINARY = ("and", "or", "implies", "iff", "U", "S")
BOUNDED_BINARY = ("U[]", "S[]")
SPELL = {"not": "!", "and": "&", "or": "|", "implies": "->", "iff": "<->"}
QUARTERS = st.integers(0, 8).map(lambda k: k * 0.25)  # bounds [s] on a grid that step lengths 0.25, 0.5 divide


@st.composite
def windows(draw: st.DrawFn) -> tuple[float, float]:
    lo = draw(QUARTERS)
    return lo, lo + draw(QUARTERS)


def formulas(max_depth: int = 4, unbounded: bool = True) -> st.SearchStrategy:
    """Tuple formulas up to ``max_depth`` levels of operators (atoms and constants are depth 0)."""
    leaves = st.sampled_from([("atom", "a"), ("atom", "b"), ("true",), ("false",)])

    def extend(kids: st.SearchStrategy) -> st.SearchStrategy:
        unary = [u for u in UNARY if unbounded or u not in ("G", "F")]
        binary = [b for b in BINARY if unbounded or b != "U"]
        return st.one_of(
            st.tuples(st.sampled_from(unary), kids),
            st.tuples(st.sampled_from(BOUNDED_UNARY), windows(), kids),
            st.tuples(st.sampled_from(binary), kids, kids),
            st.tuples(st.sampled_from(BOUNDED_BINARY), windows(), kids, kids),
        )

    strategy = leaves
    for _ in range(max_depth):
        strategy = st.one_of(leaves, extend(strategy))
    return strategy


def render(f: tuple) -> str:
    op = f[0]
    if op == "atom":
        return f[1]
    if op in ("true", "false"):
        return op
    if op in UNARY:
        return f"{SPELL.get(op, op)}({render(f[1])})"
    if op in BOUNDED_UNARY:
        (lo, hi), arg = f[1], f[2]
        return f"{op[0]}[{lo},{hi}]({render(arg)})"
    if op in BINARY:
        return f"({render(f[1])}) {SPELL.get(op, op)} ({render(f[2])})"
    (lo, hi), left, right = f[1], f[2], f[3]
    return f"({render(left)}) {op[0]}[{lo},{hi}] ({render(right)})"


def steps(lo: float, hi: float, dt: float) -> range:
    """Offsets k [steps] with lo <= k * dt <= hi, in exact arithmetic (the bounds and steps are binary fractions)."""
    lo_f, hi_f, dt_f = Fraction(lo), Fraction(hi), Fraction(dt)
    return range(math.ceil(lo_f / dt_f), math.floor(hi_f / dt_f) + 1)


def rho(f: tuple, w: list[dict[str, float]], i: int, dt: float) -> float:
    """Robustness of f at position i of the finite trace w, straight from the definitions."""
    n = len(w)
    op = f[0]
    if op == "atom":
        return w[i][f[1]]
    if op == "true":
        return INF
    if op == "false":
        return -INF
    if op == "not":
        return -rho(f[1], w, i, dt)
    if op in ("and", "or", "implies", "iff"):
        x, y = rho(f[1], w, i, dt), rho(f[2], w, i, dt)
        return {"and": min(x, y), "or": max(x, y), "implies": max(-x, y), "iff": min(max(-x, y), max(x, -y))}[op]
    if op == "X":
        return rho(f[1], w, i + 1, dt) if i + 1 < n else -INF
    if op == "Y":
        return rho(f[1], w, i - 1, dt) if i >= 1 else -INF
    if op in ("G", "F"):
        vals = [rho(f[1], w, j, dt) for j in range(i, n)]
        return min(vals) if op == "G" else max(vals)
    if op in ("O", "H"):
        vals = [rho(f[1], w, j, dt) for j in range(0, i + 1)]
        return max(vals) if op == "O" else min(vals)
    if op in ("G[]", "F[]"):
        vals = [rho(f[2], w, i + k, dt) for k in steps(*f[1], dt) if i + k < n]
        return min(vals, default=INF) if op == "G[]" else max(vals, default=-INF)
    if op in ("O[]", "H[]"):
        vals = [rho(f[2], w, i - k, dt) for k in steps(*f[1], dt) if i - k >= 0]
        return max(vals, default=-INF) if op == "O[]" else min(vals, default=INF)
    if op in ("U", "U[]"):
        left, right = f[-2], f[-1]
        offsets = range(0, n - i) if op == "U" else steps(*f[1], dt)
        best = -INF
        for k in offsets:
            j = i + k
            if j < n:
                best = max(best, min([rho(right, w, j, dt)] + [rho(left, w, m, dt) for m in range(i, j)]))
        return best
    if op in ("S", "S[]"):
        left, right = f[-2], f[-1]
        offsets = range(0, i + 1) if op == "S" else steps(*f[1], dt)
        best = -INF
        for k in offsets:
            j = i - k
            if j >= 0:
                best = max(best, min([rho(right, w, j, dt)] + [rho(left, w, m, dt) for m in range(j + 1, i + 1)]))
        return best
    raise AssertionError(op)


def sat(f: tuple, w: list[dict[str, bool]], i: int, dt: float) -> bool:
    """Boolean semantics from the definitions (a separate walk: quantifiers, not min/max over +-1)."""
    n = len(w)
    op = f[0]
    if op == "atom":
        return w[i][f[1]]
    if op in ("true", "false"):
        return op == "true"
    if op == "not":
        return not sat(f[1], w, i, dt)
    if op in ("and", "or", "implies", "iff"):
        x, y = sat(f[1], w, i, dt), sat(f[2], w, i, dt)
        return {"and": x and y, "or": x or y, "implies": (not x) or y, "iff": x == y}[op]
    if op == "X":
        return i + 1 < n and sat(f[1], w, i + 1, dt)
    if op == "Y":
        return i >= 1 and sat(f[1], w, i - 1, dt)
    if op == "G":
        return all(sat(f[1], w, j, dt) for j in range(i, n))
    if op == "F":
        return any(sat(f[1], w, j, dt) for j in range(i, n))
    if op == "O":
        return any(sat(f[1], w, j, dt) for j in range(0, i + 1))
    if op == "H":
        return all(sat(f[1], w, j, dt) for j in range(0, i + 1))
    if op == "G[]":
        return all(sat(f[2], w, i + k, dt) for k in steps(*f[1], dt) if i + k < n)
    if op == "F[]":
        return any(sat(f[2], w, i + k, dt) for k in steps(*f[1], dt) if i + k < n)
    if op == "O[]":
        return any(sat(f[2], w, i - k, dt) for k in steps(*f[1], dt) if i - k >= 0)
    if op == "H[]":
        return all(sat(f[2], w, i - k, dt) for k in steps(*f[1], dt) if i - k >= 0)
    if op in ("U", "U[]"):
        left, right = f[-2], f[-1]
        offsets = range(0, n - i) if op == "U" else steps(*f[1], dt)
        return any(
            i + k < n and sat(right, w, i + k, dt) and all(sat(left, w, m, dt) for m in range(i, i + k))
            for k in offsets
        )
    if op in ("S", "S[]"):
        left, right = f[-2], f[-1]
        offsets = range(0, i + 1) if op == "S" else steps(*f[1], dt)
        return any(
            i - k >= 0 and sat(right, w, i - k, dt) and all(sat(left, w, m, dt) for m in range(i - k + 1, i + 1))
            for k in offsets
        )
    raise AssertionError(op)


values = st.sampled_from([-2.0, -1.0, -0.5, 0.25, 1.0, 3.0])
signals = st.lists(st.fixed_dictionaries({x: values for x in ATOMS}), min_size=1, max_size=9)
step_lengths = st.sampled_from([0.25, 0.5, 1.0])


def signs(w: list[dict[str, float]]) -> list[dict[str, bool]]:
    return [{k: v > 0 for k, v in s.items()} for s in w]


@settings(max_examples=400, deadline=None)
@given(formulas(), signals, step_lengths)
def test_boolean_semantics_match_the_definitions(f, w, dt):
    formula = parse(render(f))
    trace = signs(w)
    want = [sat(f, trace, i, dt) for i in range(len(w))]
    assert truth_values(formula, trace, step_length=dt).tolist() == want
    i = len(w) // 2
    assert holds(formula, trace, i, step_length=dt) == want[i]


@settings(max_examples=400, deadline=None)
@given(formulas(), signals, step_lengths)
def test_robustness_matches_the_definitions_and_agrees_in_sign(f, w, dt):
    formula = parse(render(f))
    got = robustness_values(formula, w, step_length=dt)
    want = [rho(f, w, i, dt) for i in range(len(w))]
    assert got.tolist() == want
    truth = [sat(f, signs(w), i, dt) for i in range(len(w))]
    for r, b in zip(want, truth):  # atoms are never 0 here, so neither is any robustness: the signs agree
        assert (r > 0) == b
    assert robustness(formula, w, len(w) - 1, step_length=dt) == want[-1]


@settings(max_examples=300, deadline=None)
@given(formulas(unbounded=False), signals, step_lengths)
def test_online_evaluation_equals_the_offline_one(f, w, dt):
    formula = parse(render(f))
    for robust, trace in ((False, signs(w)), (True, w)):
        online = OnlineFormula(formula, dt, robust=robust)
        assert online.delay == future_horizon(formula, dt)
        emitted = [online.push(s) for s in trace]
        assert emitted[: online.delay] == [None] * min(online.delay, len(w))
        got = [v for v in emitted if v is not None] + online.flush()
        want = [rho(f, w, i, dt) for i in range(len(w))] if robust else [sat(f, trace, i, dt) for i in range(len(w))]
        assert got == want


@settings(max_examples=300, deadline=None)
@given(formulas(unbounded=False), signals, step_lengths)
def test_generated_evaluators_equal_the_definitions(f, w, dt):
    """The monitor's fast paths: generated past-time code, and future bounds pastified with a delay (Boolean and
    robustness)."""
    formula = parse(render(f))
    trace = signs(w)
    want = [sat(f, trace, i, dt) for i in range(len(w))]
    made = pastify(formula, dt)
    if made is None:  # a bounded until: OnlineFormula's business
        assert "U[" in str(formula)
        return
    delayed = DelayedFormula(formula, dt)
    assert delayed.delay == made[1] == future_horizon(formula, dt)
    got = [v for v in (delayed.push(s) for s in trace) if v is not None] + delayed.flush()
    assert got == want
    if not has_future_operators(formula):
        past = PastFormula(formula, dt)
        assert [past.push(s) for s in trace] == want
        clone = pickle.loads(pickle.dumps(past))
        assert clone.push(trace[0]) == past.push(trace[0])
    # robustness: the same generated code over floats (bounded or lagged S are left to OnlineFormula)
    try:
        robust = DelayedFormula(formula, dt, robust=True)
    except ValueError:
        assert "S[" in str(formula)
        return
    got = [v for v in (robust.push(s) for s in w) if v is not None] + robust.flush()
    assert got == [rho(f, w, i, dt) for i in range(len(w))]


@settings(max_examples=200, deadline=None)
@given(formulas(max_depth=3, unbounded=False), signals, step_lengths)
def test_monitor_of_a_bounded_invariant_counts_every_false_position(f, w, dt):
    body = parse(render(f))
    # O[0,0] f is f, and puts every body (also one of X, & ... only) on the past-time / bounded path
    m = RuleMonitor(f"G(O[0,0]({body}))", "r", step_length=dt, robust=True)
    trace = signs(w)
    truth = [sat(f, trace, i, dt) for i in range(len(w))]
    verdicts, robust = [], []
    for lab, sig in zip(trace, w):
        verdicts.append(m.step(lab, sig))
        robust.append(m.last_robustness)
    want = [rho(f, w, i, dt) for i in range(len(w))]
    assert all(math.isnan(r) for r in robust[: m.delay])  # positions not judged yet
    assert robust[m.delay:] == want[: max(len(w) - m.delay, 0)]
    judged = [k - m.delay for k, v in enumerate(verdicts) if v is Verdict.VIOLATED]
    assert judged == [i for i, ok in enumerate(truth[: max(len(w) - m.delay, 0)]) if not ok]
    m.finish()
    assert m.violation_steps == [i for i, ok in enumerate(truth) if not ok]
    assert m.compliance == pytest.approx(sum(truth) / len(w))


def test_bounds_are_seconds_of_simulated_time():
    trace = [{"a": x} for x in (0, 0, 0, 1, 0, 0)]
    # F[0,0.06] at 0.02 s per step looks 3 steps ahead: step 0 sees the `a` at step 3
    assert truth_values("F[0,0.06] a", trace, step_length=0.02).tolist() == [True, True, True, True, False, False]
    assert truth_values("F[0,0.05] a", trace, step_length=0.02).tolist() == [False, True, True, True, False, False]
    # the window of 0.3 s at 0.02 s is 15 steps despite decimal rounding (0.3 / 0.02 = 14.999...)
    assert future_horizon(parse("F[0,0.3] a"), 0.02) == 15
    # a window holding no step: F false, G true, O false
    assert truth_values("F[0.01,0.015] a", trace, step_length=0.02).tolist() == [False] * 6
    assert truth_values("G[0.01,0.015] a", trace, step_length=0.02).tolist() == [True] * 6
    # past the end of the trace the window is cut: G[0,5] a holds at the last step when a does
    assert holds("G[0,5] a", [{"a": True}], 0) and not holds("F[1,2] a", [{"a": True}], 0)


def test_bounded_rules_monitored_online_with_their_delay():
    rule = "G(lane_change -> F[0,2] rightmost_lane)"
    m = RuleMonitor(rule, "return", step_length=1.0)
    assert m.delay == 2
    trace = [dict(lane_change=a, rightmost_lane=b) for a, b in [(1, 0), (0, 0), (0, 1), (1, 0), (0, 0)]]
    verdicts = [m.step(s) for s in trace]
    assert verdicts == [Verdict.UNDECIDED] * 5  # position 3 is judged only at the end (its window runs past it)
    assert m.finish() is Verdict.VIOLATED and m.violation_steps == [3]
    m2 = RuleMonitor("G(O[0,2] dense | rightmost_lane)", "grace", step_length=1.0)
    assert m2.delay == 0
    got = [m2.step(dict(dense=d, rightmost_lane=r)) for d, r in [(1, 1), (0, 0), (0, 0), (0, 0), (0, 1)]]
    assert [v is Verdict.VIOLATED for v in got] == [False, False, False, True, False]


def test_monitor_rejects_what_it_cannot_monitor():
    with pytest.raises(ValueError, match="step_length"):
        RuleMonitor("G(O[0,2] a)")
    with pytest.raises(ValueError, match="mixes past-time"):
        RuleMonitor("G(a -> F(O b))", step_length=0.1)
    with pytest.raises(ValueError, match="mixes past-time"):
        RuleMonitor("F[0,1] a", step_length=0.1)
    RuleMonitor("G(Y a -> X b)")  # no time bounds: no step length needed


def test_a_monitor_pickles_mid_episode():
    m = RuleMonitor("G(a -> F[0,3] b)", "r", step_length=1.0, robust=True)
    for x in (1.0, -1.0, -2.0):
        m.step({"a": x > 0, "b": False}, {"a": x, "b": -1.0})
    clone = pickle.loads(pickle.dumps(m))
    for mon in (m, clone):
        mon.step({"a": False, "b": False}, {"a": -1.0, "b": -1.0})
    assert m.finish() is clone.finish() is Verdict.VIOLATED
    assert m.violation_steps == clone.violation_steps == [0]


@pytest.mark.parametrize(
    ("text", "column", "fragment"),
    [
        ("G[5,1] a", 2, "need a <= b"),
        ("F[0,2 a", 7, "expected ']'"),
        ("a U[x,1] b", 5, "a number of seconds"),
        ("X[0,1] a", 2, "'X' takes no time bounds"),
        ("G(a -> O[3,2.5] b)", 9, "need a <= b"),
    ],
)
def test_bound_errors_name_the_column(text, column, fragment):
    with pytest.raises(FormulaError) as info:
        parse(text)
    assert info.value.column == column
    assert fragment in str(info.value)


@settings(max_examples=300, deadline=None)
@given(formulas())
def test_printing_round_trips(f):
    formula = parse(render(f))
    assert parse(str(formula)) == formula
    assert pickle.loads(pickle.dumps(formula)) == formula


def test_integer_bounds_equal_float_ones():
    assert Once(parse("a"), 0, 5) == Once(parse("a"), 0.0, 5.0) == parse("O[0,5] a")
    assert str(parse("a S b")) == "a S b" and str(parse("O[0,1.5] a")) == "O[0,1.5] a"


# ----------------------------------------------------------------------------------------------------- RTAMT
# The shared fragment: RTAMT's `prev` and `next` are weak at the trace's ends (ours are strong) and its `iff` is
# -|a - b|, so Y, X and <-> are left out; everything else has the same discrete-time semantics.

RTAMT_NAMES = {"not": "not", "and": "and", "or": "or", "implies": "implies", "G": "always", "F": "eventually",
               "O": "once", "H": "historically", "U": "until", "S": "since"}


def rtamt_text(f: tuple) -> str:
    op = f[0]
    if op == "atom":
        return f[1]
    if op in ("G", "F", "O", "H", "not"):
        return f"{RTAMT_NAMES[op]}({rtamt_text(f[1])})"
    if op in BOUNDED_UNARY:
        (lo, hi), arg = f[1], f[2]
        return f"{RTAMT_NAMES[op[0]]}[{int(lo)},{int(hi)}]({rtamt_text(arg)})"
    if op in ("and", "or", "implies", "U", "S"):
        return f"({rtamt_text(f[1])}) {RTAMT_NAMES[op]} ({rtamt_text(f[2])})"
    (lo, hi), left, right = f[1], f[2], f[3]
    return f"({rtamt_text(left)}) {RTAMT_NAMES[op[0]]}[{int(lo)},{int(hi)}] ({rtamt_text(right)})"


def shared_fragment(max_depth: int = 4) -> st.SearchStrategy:
    leaves = st.sampled_from([("atom", "a"), ("atom", "b")])
    whole = st.integers(0, 3).flatmap(lambda lo: st.tuples(st.just(float(lo)), st.integers(lo, lo + 3).map(float)))

    def extend(kids: st.SearchStrategy) -> st.SearchStrategy:
        return st.one_of(
            st.tuples(st.sampled_from(["not", "G", "F", "O", "H"]), kids),
            st.tuples(st.sampled_from(BOUNDED_UNARY), whole, kids),
            st.tuples(st.sampled_from(["and", "or", "implies", "U", "S"]), kids, kids),
            st.tuples(st.sampled_from(BOUNDED_BINARY), whole, kids, kids),
        )

    strategy = leaves
    for _ in range(max_depth):
        strategy = st.one_of(leaves, extend(strategy))
    return strategy


# RTAMT 0.4.10 needs a trace longer than the widest window (bounds here reach 6 steps): shorter ones make it
# combine operand streams of different lengths (IndexError)
real_signals = st.lists(
    st.fixed_dictionaries({x: st.floats(-10, 10, allow_nan=False) for x in ATOMS}), min_size=8, max_size=14
)


@settings(max_examples=150, deadline=None)
@given(shared_fragment(), real_signals)
def test_robustness_equals_rtamt_on_the_shared_fragment(f, w):
    rtamt = pytest.importorskip("rtamt")  # a [test] extra
    spec = rtamt.StlDiscreteTimeSpecification()
    for x in ATOMS:
        spec.declare_var(x, "float")
    spec.spec = rtamt_text(f)
    spec.parse()
    data = {"time": list(range(len(w))), **{x: [s[x] for s in w] for x in ATOMS}}
    theirs = np.array([v for _, v in spec.evaluate(data)], dtype=float)
    ours = robustness_values(parse(render(f)), w)
    finite = np.isfinite(theirs)
    assert np.array_equal(finite, np.isfinite(ours)) and np.array_equal(np.sign(theirs), np.sign(ours))
    np.testing.assert_allclose(ours[finite], theirs[finite], atol=1e-9, rtol=0)
