"""Online evaluation of the past-time and bounded fragment: one value per step, O(1) amortised per operator.

A formula without unbounded future operators (``G``, ``F``, ``U`` without bounds) is compiled to a pipeline of
stream operators, children first. Each operator turns the stream of its operands' values (one per trace
position, in order) into its own stream. Past-time operators (``Y``, ``O``, ``H``, ``S``) emit the value of
position t when they receive position t; a future-bounded operator (``X``, ``F[a,b]``, ``G[a,b]``,
``U[a,b]``) needs its window's last position first, so it emits position ``t - b`` when it receives t: the
formula's *delay* is the sum of those look-aheads along its deepest path (`ltl.future_horizon`). Binary
operators align operands of different delay with a FIFO. At the end of the trace, ``flush()`` emits the
remaining positions with windows cut at the last step (the finite-trace semantics of `tprl_sumo.ltl`).

Two value domains, same code: Boolean (``and``/``or`` as ``min``/``max`` on bools) and robustness (floats,
``+-inf`` for empty windows). Windows use monotone deques (``O``, ``H``, ``F``, ``G``: sliding max / min) and a
two-stack queue over an associative segment summary (``U``, ``S``), so every operator costs O(1) amortised per
step whatever its window length. Semantics and the delay: docs/rules.md, "Time bounds and past-time operators".
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from tprl_sumo.ltl import (
    TRUE,
    And,
    Atom,
    BoundedFinally,
    BoundedGlobally,
    BoundedUntil,
    Const,
    Formula,
    Historically,
    Iff,
    Implies,
    Next,
    Not,
    Once,
    Or,
    Previous,
    Since,
    atoms,
    has_unbounded_future,
    step_window,
)

__all__ = ["OnlineFormula", "PastFormula", "DelayedFormula", "pastify"]

_INF = math.inf

# A stream operator: push(inputs) -> value or _NONE (nothing to emit yet); tail(inputs) -> the remaining values.
_NONE: Any = object()


class _Domain:
    """The value domain: Boolean (``robust=False``) or robustness floats."""

    __slots__ = ("robust", "top", "bottom")

    def __init__(self, robust: bool) -> None:
        self.robust = robust
        self.top: Any = _INF if robust else True  # value of an empty minimum (G, H) and of `true`
        self.bottom: Any = -_INF if robust else False  # value of an empty maximum (F, O, U, S) and of `false`


class _Op:
    """A stream operator with its delay [steps] (how many positions it emits behind the newest input)."""

    __slots__ = ("delay",)

    def __init__(self, delay: int) -> None:
        self.delay = delay

    def reset(self) -> None:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    def push(self, labels: Mapping[str, Any]) -> Any:  # pragma: no cover
        raise NotImplementedError

    def tail(self) -> list[Any]:  # pragma: no cover
        raise NotImplementedError


class _Leaf(_Op):
    """An operator without state or delay: a label or a constant."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__(0)

    def reset(self) -> None:
        pass

    def tail(self) -> list[Any]:
        return []


class _AtomOp(_Leaf):
    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        super().__init__()
        self.name = name

    def push(self, labels: Mapping[str, Any]) -> Any:
        return labels[self.name]


class _ConstOp(_Leaf):
    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        super().__init__()
        self.value = value

    def push(self, labels: Mapping[str, Any]) -> Any:
        return self.value


class _Delayed(_Op):
    """The child's stream, ``extra`` positions later (aligns the operands of a binary operator)."""

    __slots__ = ("child", "extra", "fifo")

    def __init__(self, child: _Op, extra: int) -> None:
        super().__init__(child.delay + extra)
        self.child = child
        self.extra = extra
        self.fifo: deque[Any] = deque()

    def reset(self) -> None:
        self.child.reset()
        self.fifo.clear()

    def push(self, labels: Mapping[str, Any]) -> Any:
        x = self.child.push(labels)
        if x is _NONE:
            return _NONE
        fifo = self.fifo
        fifo.append(x)
        if len(fifo) > self.extra:
            return fifo.popleft()
        return _NONE

    def tail(self) -> list[Any]:
        out = list(self.fifo)
        self.fifo.clear()
        return out + self.child.tail()


class _Map(_Op):
    """A pointwise operator of one or two aligned operands (``!``, ``&``, ``|``, ``->``, ``<->``)."""

    __slots__ = ("children", "fn")

    def __init__(self, children: tuple[_Op, ...], fn: Callable[..., Any]) -> None:
        super().__init__(children[0].delay)
        self.children = children
        self.fn = fn

    def reset(self) -> None:
        for c in self.children:
            c.reset()

    def push(self, labels: Mapping[str, Any]) -> Any:
        xs = [c.push(labels) for c in self.children]
        if xs[0] is _NONE:
            return _NONE
        return self.fn(*xs)

    def tail(self) -> list[Any]:
        tails = [c.tail() for c in self.children]
        return [self.fn(*xs) for xs in zip(*tails)]


class _Previous(_Op):
    """``Y``: the previous position's value (``bottom`` at the first position)."""

    __slots__ = ("child", "bottom", "last")

    def __init__(self, child: _Op, dom: _Domain) -> None:
        super().__init__(child.delay)
        self.child = child
        self.bottom = dom.bottom
        self.last: Any = dom.bottom

    def reset(self) -> None:
        self.child.reset()
        self.last = self.bottom

    def push(self, labels: Mapping[str, Any]) -> Any:
        x = self.child.push(labels)
        if x is _NONE:
            return _NONE
        out, self.last = self.last, x
        return out

    def tail(self) -> list[Any]:
        out = []
        for x in self.child.tail():
            out.append(self.last)
            self.last = x
        return out


class _Extremum:
    """Sliding maximum (``sign`` = 1) or minimum (``sign`` = -1) of a stream over a window of positions.

    A monotone deque of (position, value): each value enters and leaves once, O(1) amortised.
    """

    __slots__ = ("q", "maximum")

    def __init__(self, maximum: bool) -> None:
        self.q: deque[tuple[int, Any]] = deque()
        self.maximum = maximum

    def clear(self) -> None:
        self.q.clear()

    def add(self, pos: int, x: Any) -> None:
        q = self.q
        if self.maximum:
            while q and x >= q[-1][1]:
                q.pop()
        else:
            while q and x <= q[-1][1]:
                q.pop()
        q.append((pos, x))

    def evict_before(self, first: float) -> None:
        q = self.q
        while q and q[0][0] < first:
            q.popleft()

    def value(self, empty: Any) -> Any:
        return self.q[0][1] if self.q else empty


class _PastWindow(_Op):
    """``O[a,b]`` (maximum) / ``H[a,b]`` (minimum) over the positions j with a <= t - j <= b [steps].

    A position enters the window a steps after it arrived (an a-step FIFO) and leaves it b steps after.
    """

    __slots__ = ("child", "k_lo", "k_hi", "empty", "win", "fifo", "pos")

    def __init__(self, child: _Op, k_lo: int, k_hi: float, maximum: bool, dom: _Domain) -> None:
        super().__init__(child.delay)
        self.child = child
        self.k_lo = k_lo
        self.k_hi = k_hi
        self.empty = dom.bottom if maximum else dom.top
        self.win = _Extremum(maximum)
        self.fifo: deque[Any] = deque()
        self.pos = 0

    def reset(self) -> None:
        self.child.reset()
        self.win.clear()
        self.fifo.clear()
        self.pos = 0

    def _one(self, x: Any) -> Any:
        t = self.pos
        self.pos = t + 1
        k_lo = self.k_lo
        if k_lo:
            fifo = self.fifo
            fifo.append(x)
            if len(fifo) <= k_lo:
                return self.empty
            x = fifo.popleft()
        win = self.win
        win.add(t - k_lo, x)
        win.evict_before(t - self.k_hi)
        return win.value(self.empty)

    def push(self, labels: Mapping[str, Any]) -> Any:
        x = self.child.push(labels)
        if x is _NONE:
            return _NONE
        return self._one(x)

    def tail(self) -> list[Any]:
        return [self._one(x) for x in self.child.tail()]


class _FutureWindow(_Op):
    """``F[a,b]`` (maximum) / ``G[a,b]`` (minimum) / ``X`` (= F[1,1]): emits position i once i + b arrived."""

    __slots__ = ("child", "k_lo", "k_hi", "empty", "win", "pos", "emitted")

    def __init__(self, child: _Op, k_lo: int, k_hi: int, maximum: bool, dom: _Domain) -> None:
        super().__init__(child.delay + k_hi)
        self.child = child
        self.k_lo = k_lo
        self.k_hi = k_hi
        self.empty = dom.bottom if maximum else dom.top
        self.win = _Extremum(maximum)
        self.pos = 0
        self.emitted = 0

    def reset(self) -> None:
        self.child.reset()
        self.win.clear()
        self.pos = 0
        self.emitted = 0

    def _emit(self, i: int) -> Any:
        self.emitted = i + 1
        self.win.evict_before(i + self.k_lo)
        return self.win.value(self.empty)

    def push(self, labels: Mapping[str, Any]) -> Any:
        x = self.child.push(labels)
        if x is _NONE:
            return _NONE
        m = self.pos
        self.pos = m + 1
        self.win.add(m, x)
        i = m - self.k_hi
        if i < 0:
            return _NONE
        return self._emit(i)

    def tail(self) -> list[Any]:
        out = []
        for x in self.child.tail():  # the child's last positions: emit as during the trace
            m = self.pos
            self.pos = m + 1
            self.win.add(m, x)
            if m - self.k_hi >= 0:
                out.append(self._emit(m - self.k_hi))
        # then every position not emitted yet, with its window cut at the trace's end
        out.extend(self._emit(i) for i in range(self.emitted, self.pos))
        return out


class _TwoStack:
    """A FIFO of (position, element) with the aggregate of its elements in time order, O(1) amortised.

    ``combine(older, newer)`` must be associative with identity ``unit``. The front stack holds the oldest
    elements with the aggregate from each one to the newest of the front stack; the back stack the newer ones
    with one running aggregate. Popping an empty front moves the back over (each element moves once).
    """

    __slots__ = ("combine", "unit", "front", "back", "back_agg")

    def __init__(self, combine: Callable[[Any, Any], Any], unit: Any) -> None:
        self.combine = combine
        self.unit = unit
        self.front: list[tuple[int, Any]] = []  # (position, aggregate of this .. newest in front); top = oldest
        self.back: list[tuple[int, Any]] = []  # (position, element), oldest first
        self.back_agg = unit

    def clear(self) -> None:
        self.front.clear()
        self.back.clear()
        self.back_agg = self.unit

    def push(self, pos: int, element: Any) -> None:
        self.back.append((pos, element))
        self.back_agg = self.combine(self.back_agg, element)

    def evict_before(self, first: int) -> None:
        front = self.front
        while True:
            if not front:
                back = self.back
                if not back or back[0][0] >= first:
                    return
                agg = self.unit
                combine = self.combine
                for pos, element in reversed(back):
                    agg = combine(element, agg)
                    front.append((pos, agg))
                back.clear()
                self.back_agg = self.unit
            if front[-1][0] >= first:
                return
            front.pop()

    def value(self) -> Any:
        if self.front:
            return self.combine(self.front[-1][1], self.back_agg)
        return self.back_agg


def _until_combine(older: tuple[Any, Any], newer: tuple[Any, Any]) -> tuple[Any, Any]:
    """Summary (min left, max over witnesses j of min(right_j, left before j)) of two adjacent segments."""
    a1, b1 = older
    a2, b2 = newer
    return (a1 if a1 <= a2 else a2, max(b1, a1 if a1 <= b2 else b2))


def _since_combine(older: tuple[Any, Any], newer: tuple[Any, Any]) -> tuple[Any, Any]:
    """Summary (min left, max over witnesses j of min(right_j, left after j)) of two adjacent segments."""
    a1, b1 = older
    a2, b2 = newer
    return (a1 if a1 <= a2 else a2, max(b2, a2 if a2 <= b1 else b1))


class _BoundedUntil(_Op):
    """``l U[a,b] r`` at i = min(min l[i .. i+a-1], max_{j in [i+a, i+b]} min(r_j, min l[i+a .. j-1])).

    Emits position i once i + b arrived; the second part is the until summary of the window [i+a, i+b] in a
    two-stack queue, the first a sliding minimum of l over the a positions before the window.
    """

    __slots__ = ("left", "right", "k_lo", "k_hi", "dom", "seg", "pre", "waiting", "pos", "emitted")

    def __init__(self, left: _Op, right: _Op, k_lo: int, k_hi: int, dom: _Domain) -> None:
        super().__init__(left.delay + k_hi)
        self.left = left
        self.right = right
        self.k_lo = k_lo
        self.k_hi = k_hi
        self.dom = dom
        self.seg = _TwoStack(_until_combine, (dom.top, dom.bottom))
        self.pre = _Extremum(maximum=False)  # l over [i, i+a-1] for the next position i to emit
        self.waiting: deque[tuple[int, Any]] = deque()  # l of positions not yet before any emitted window
        self.pos = 0
        self.emitted = 0

    def reset(self) -> None:
        self.left.reset()
        self.right.reset()
        self.seg.clear()
        self.pre.clear()
        self.waiting.clear()
        self.pos = 0
        self.emitted = 0

    def _add(self, lv: Any, rv: Any) -> None:
        m = self.pos
        self.pos = m + 1
        self.seg.push(m, (lv, rv))
        if self.k_lo:
            self.waiting.append((m, lv))

    def _emit(self, i: int) -> Any:
        self.emitted = i + 1
        seg = self.seg
        k_lo = self.k_lo
        seg.evict_before(i + k_lo)
        if i + k_lo >= self.pos:  # the window starts after the trace's end
            return self.dom.bottom
        found = seg.value()[1]
        if not k_lo:
            return found
        pre = self.pre
        waiting = self.waiting
        last = i + k_lo - 1
        while waiting and waiting[0][0] <= last:
            pos, lv = waiting.popleft()
            pre.add(pos, lv)
        pre.evict_before(i)
        before = pre.value(self.dom.top)
        return before if before <= found else found

    def push(self, labels: Mapping[str, Any]) -> Any:
        lv = self.left.push(labels)
        rv = self.right.push(labels)
        if lv is _NONE:
            return _NONE
        self._add(lv, rv)
        i = self.pos - 1 - self.k_hi
        if i < 0:
            return _NONE
        return self._emit(i)

    def tail(self) -> list[Any]:
        out = []
        for lv, rv in zip(self.left.tail(), self.right.tail()):  # as during the trace
            self._add(lv, rv)
            if self.pos - 1 - self.k_hi >= 0:
                out.append(self._emit(self.pos - 1 - self.k_hi))
        out.extend(self._emit(i) for i in range(self.emitted, self.pos))  # windows cut at the trace's end
        return out


class _Since(_Op):
    """``l S[a,b] r`` at t = min(min l[t-a+1 .. t], max_{j in [t-b, t-a]} min(r_j, min l[j+1 .. t-a])).

    The second part is the since summary of the window [t-b, t-a] (two-stack queue; a running recursion when b
    is infinite), the first a sliding minimum of l over the last a positions.
    """

    __slots__ = ("left", "right", "k_lo", "k_hi", "dom", "seg", "recent", "fifo", "acc", "pos")

    def __init__(self, left: _Op, right: _Op, k_lo: int, k_hi: float, dom: _Domain) -> None:
        super().__init__(left.delay)
        self.left = left
        self.right = right
        self.k_lo = k_lo
        self.k_hi = k_hi
        self.dom = dom
        self.seg = _TwoStack(_since_combine, (dom.top, dom.bottom))
        self.recent = _Extremum(maximum=False)
        self.fifo: deque[tuple[Any, Any]] = deque()
        self.acc: Any = dom.bottom
        self.pos = 0

    def reset(self) -> None:
        self.left.reset()
        self.right.reset()
        self.seg.clear()
        self.recent.clear()
        self.fifo.clear()
        self.acc = self.dom.bottom
        self.pos = 0

    def _one(self, lv: Any, rv: Any) -> Any:
        t = self.pos
        self.pos = t + 1
        k_lo = self.k_lo
        if k_lo:
            self.recent.add(t, lv)
            self.recent.evict_before(t - k_lo + 1)
            self.fifo.append((lv, rv))
            if len(self.fifo) <= k_lo:
                return self.dom.bottom
            lv, rv = self.fifo.popleft()
        j = t - k_lo  # the position that enters the window [t-b, t-a] now
        if math.isinf(self.k_hi):
            acc = self.acc
            acc = max(rv, lv if lv <= acc else acc)
            self.acc = acc
            found = acc
        else:
            seg = self.seg
            seg.push(j, (lv, rv))
            seg.evict_before(t - int(self.k_hi))
            found = seg.value()[1]
        if not k_lo:
            return found
        before = self.recent.value(self.dom.top)
        return before if before <= found else found

    def push(self, labels: Mapping[str, Any]) -> Any:
        lv = self.left.push(labels)
        rv = self.right.push(labels)
        if lv is _NONE:
            return _NONE
        return self._one(lv, rv)

    def tail(self) -> list[Any]:
        return [self._one(lv, rv) for lv, rv in zip(self.left.tail(), self.right.tail())]


def _r_not(x: Any) -> Any:
    return -x


def _r_implies(x: Any, y: Any) -> Any:
    return max(-x, y)


def _r_iff(x: Any, y: Any) -> Any:
    return min(max(-x, y), max(x, -y))


def _b_not(x: Any) -> bool:
    return not x


def _b_and(x: Any, y: Any) -> bool:
    return bool(x) and bool(y)


def _b_or(x: Any, y: Any) -> bool:
    return bool(x) or bool(y)


def _b_implies(x: Any, y: Any) -> bool:
    return (not x) or bool(y)


def _b_iff(x: Any, y: Any) -> bool:
    return (not x) == (not y)


# module-level functions (not lambdas), so that a monitor in the middle of an episode pickles
_ROBUST_MAPS: dict[type, Callable[..., Any]] = {Not: _r_not, And: min, Or: max, Implies: _r_implies, Iff: _r_iff}
_BOOL_MAPS: dict[type, Callable[..., Any]] = {Not: _b_not, And: _b_and, Or: _b_or, Implies: _b_implies, Iff: _b_iff}


def _pointwise(kind: type, dom: _Domain) -> Callable[..., Any]:
    return (_ROBUST_MAPS if dom.robust else _BOOL_MAPS)[kind]


def _build(f: Formula, dom: _Domain, dt: float) -> _Op:
    """The operator pipeline of ``f`` (iteratively safe for the parser's nesting limit of 100)."""
    if isinstance(f, Atom):
        return _AtomOp(f.name) if dom.robust else _BoolAtom(f.name)
    if isinstance(f, Const):
        return _ConstOp(dom.top if f.value else dom.bottom)
    if isinstance(f, Not):
        return _Map((_build(f.arg, dom, dt),), _pointwise(Not, dom))
    if isinstance(f, (And, Or, Implies, Iff)):
        left = _build(f.left, dom, dt)
        right = _build(f.right, dom, dt)
        left, right = _align(left, right)
        return _Map((left, right), _pointwise(type(f), dom))
    if isinstance(f, Previous):
        return _Previous(_build(f.arg, dom, dt), dom)
    if isinstance(f, Next):
        return _FutureWindow(_build(f.arg, dom, dt), 1, 1, True, dom)
    if isinstance(f, (Once, Historically, BoundedFinally, BoundedGlobally)):
        k_lo, k_hi = step_window(f.lo, f.hi, dt)
        maximum = isinstance(f, (Once, BoundedFinally))
        if k_hi < k_lo:  # no step in the window: the empty maximum / minimum
            return _ConstOp(dom.bottom if maximum else dom.top)
        child = _build(f.arg, dom, dt)
        if isinstance(f, (Once, Historically)):
            return _PastWindow(child, k_lo, k_hi, maximum, dom)
        return _FutureWindow(child, k_lo, int(k_hi), maximum, dom)
    if isinstance(f, (BoundedUntil, Since)):
        k_lo, k_hi = step_window(f.lo, f.hi, dt)
        if k_hi < k_lo:
            return _ConstOp(dom.bottom)
        left = _build(f.left, dom, dt)
        right = _build(f.right, dom, dt)
        left, right = _align(left, right)
        if isinstance(f, Since):
            return _Since(left, right, k_lo, k_hi, dom)
        return _BoundedUntil(left, right, k_lo, int(k_hi), dom)
    raise ValueError(f"{f} is outside the past-time and bounded fragment (unbounded G, F or U)")


class _BoolAtom(_AtomOp):
    __slots__ = ()

    def push(self, labels: Mapping[str, Any]) -> Any:
        return bool(labels[self.name])


def _align(left: _Op, right: _Op) -> tuple[_Op, _Op]:
    """Delay the operand that is ahead so both emit the same position at every step."""
    if left.delay < right.delay:
        return _Delayed(left, right.delay - left.delay), right
    if right.delay < left.delay:
        return left, _Delayed(right, left.delay - right.delay)
    return left, right


class OnlineFormula:
    """Online evaluation of one formula of the past-time and bounded fragment, position by position.

    ``push(labels)`` takes the atoms of the next step and returns the formula's value at position
    ``steps - 1 - delay`` (None while the first ``delay`` steps are still ahead); ``flush()`` returns the values of
    the last ``delay`` positions at the end of the trace. ``robust``: values are robustness numbers (the labels
    map atoms to floats) instead of truth values.

    Args:
        formula: a formula without unbounded ``G``, ``F``, ``U``.
        step_length: the trace's step [s], to turn time bounds into steps.
        robust: robustness (floats) instead of Boolean values.
    """

    __slots__ = ("formula", "robust", "delay", "atoms", "_root")

    def __init__(self, formula: Formula, step_length: float, *, robust: bool = False) -> None:
        if has_unbounded_future(formula):
            raise ValueError(
                f"{formula} has an unbounded G, F or U: only the past-time and bounded fragment is monitored "
                "position by position (unbounded rules use formula progression)"
            )
        self.formula = formula
        self.robust = robust
        self._root = _build(formula, _Domain(robust), step_length)
        self.delay: int = self._root.delay  #: [steps] how far the emitted position lags the newest step
        self.atoms: tuple[str, ...] = tuple(sorted(atoms(formula)))

    def reset(self) -> None:
        """Forget every step (a new trace)."""
        self._root.reset()

    def push(self, labels: Mapping[str, Any]) -> Any:
        """Add the next step; the value of the position ``delay`` steps back, or None before it exists."""
        out = self._root.push(labels)
        return None if out is _NONE else out

    def flush(self) -> list[Any]:
        """End of the trace: the values of the positions not emitted yet, windows cut at the last step."""
        return self._root.tail()


# ----------------------------------------------------------------------------------------------------------------
# Generated code for the Boolean past-time fragment (delay 0): one function per formula, O(1) state per operator
# ----------------------------------------------------------------------------------------------------------------

_FAR = -(1 << 62)  # "never": a position before any trace


_GENERATED_GLOBALS = {"__builtins__": {}, "deque": deque, "INF": math.inf, "min": min, "max": max, "len": len}


class PastFormula:
    """Value of a past-time formula (no future operator, so no delay) at each new step, in one generated call.

    The same values as ``OnlineFormula(formula, step_length, robust=robust)`` (tested). Boolean: the state is a
    list of last-seen positions: ``O[a,b] f`` is true when the latest position with f true at or before t - a is
    no earlier than t - b, ``H`` is its dual over the positions with f false, ``l S[a,b] r`` checks the latest r at
    or before t - a against t - b and against the latest position where l failed. Robustness (``robust=True``):
    ``O``/``H`` keep a monotone deque of their window (a running max / min when unbounded), ``l S r`` the
    recursion ``max(r, min(l, previous))``; a bounded or lagged ``S`` is not generated (ValueError: use
    OnlineFormula). For a > 0 the positions not yet a steps old wait in a deque. O(1) amortised per operator.
    """

    __slots__ = ("formula", "atoms", "robust", "_fn", "_init", "_state", "_source")
    delay = 0  #: [steps] a past-time formula is judged at the step itself

    def __init__(self, formula: Formula, step_length: float, *, robust: bool = False) -> None:
        from tprl_sumo.ltl import has_future_operators

        if has_future_operators(formula):
            raise ValueError(f"{formula} has a future operator: use OnlineFormula (it has a delay)")
        self.formula = formula
        self.robust = robust
        self.atoms: tuple[str, ...] = tuple(sorted(atoms(formula)))
        gen = _RobustCodegen(step_length) if robust else _PastCodegen(step_length)
        result = gen.emit(formula)
        lines = ["def step(L, S):", "    t = S[0]", "    S[0] = t + 1", *gen.lines, f"    return {result}"]
        self._source = "\n".join(lines)
        namespace: dict[str, Any] = {}
        exec(self._source, _GENERATED_GLOBALS, namespace)  # generated from a validated AST
        self._fn = namespace["step"]
        self._init = gen.init
        self.reset()

    def reset(self) -> None:
        """Forget every step (a new trace)."""
        self._state = [0, *(deque() if kind == "deque" else value for kind, value in self._init)]

    def push(self, labels: Mapping[str, Any]) -> bool:
        """The formula's truth at the new step."""
        return self._fn(labels, self._state)

    def flush(self) -> list[Any]:
        """End of the trace: nothing is pending (no delay)."""
        return []

    def __reduce__(self) -> tuple:  # the generated function is rebuilt from its source
        return (_rebuild_past, (self.formula, self._state_copy(), self._source, self._init, self.robust))

    def _state_copy(self) -> list[Any]:
        return [deque(x) if isinstance(x, deque) else x for x in self._state]


def _rebuild_past(
    formula: Formula, state: list[Any], source: str, init: list[tuple[str, Any]], robust: bool
) -> PastFormula:
    obj = PastFormula.__new__(PastFormula)
    obj.formula = formula
    obj.robust = robust
    obj.atoms = tuple(sorted(atoms(formula)))
    obj._source = source
    namespace: dict[str, Any] = {}
    exec(source, _GENERATED_GLOBALS, namespace)  # the source generated before pickling
    obj._fn = namespace["step"]
    obj._init = init
    obj._state = state
    return obj


class _PastCodegen:
    """Emits one statement block per node (children first); each node's value is a local ``v<i>``."""

    def __init__(self, step_length: float) -> None:
        self.dt = step_length
        self.lines: list[str] = []
        self.init: list[tuple[str, Any]] = []  # state slots after S[0] = t: ("int", value) or ("deque", None)
        self.count = 0

    def var(self) -> str:
        self.count += 1
        return f"v{self.count}"

    def slot(self, kind: str = "int", value: Any = _FAR) -> str:
        """A new state slot: ("int" or "float", initial value) or ("deque", None)."""
        self.init.append((kind, value))
        return f"S[{len(self.init)}]"

    def add(self, line: str) -> None:
        self.lines.append("    " + line)

    def latest(self, cond: str, k_lo: int) -> str:
        """A slot holding the latest position j <= t - k_lo at which ``cond`` was true (``_FAR``: none)."""
        last = self.slot()
        if k_lo == 0:
            self.add(f"if {cond}: {last} = t")
            return last
        pend = self.slot("deque", None)
        self.add(f"if {cond}: {pend}.append(t)")
        self.add(f"while {pend} and {pend}[0] <= t - {k_lo}: {last} = {pend}.popleft()")
        return last

    def emit(self, f: Formula) -> str:
        v = self.var()
        if isinstance(f, Atom):
            self.add(f"{v} = not not L[{f.name!r}]")  # names are validated identifiers
        elif isinstance(f, Const):
            self.add(f"{v} = {f.value!r}")
        elif isinstance(f, Not):
            self.add(f"{v} = not {self.emit(f.arg)}")
        elif isinstance(f, (And, Or, Implies, Iff)):
            a, b = self.emit(f.left), self.emit(f.right)
            expr = {And: f"{a} and {b}", Or: f"{a} or {b}", Implies: f"(not {a}) or {b}", Iff: f"{a} == {b}"}
            self.add(f"{v} = {expr[type(f)]}")
        elif isinstance(f, Previous):
            x = self.emit(f.arg)
            prev = self.slot("int", False)
            self.add(f"{v} = {prev}")
            self.add(f"{prev} = {x}")
        elif isinstance(f, (Once, Historically)):
            k_lo, k_hi = step_window(f.lo, f.hi, self.dt)
            x = self.emit(f.arg)
            if k_hi < k_lo:
                self.add(f"{v} = {isinstance(f, Historically)!r}")
                return v
            cond = x if isinstance(f, Once) else f"not {x}"
            last = self.latest(cond, k_lo)
            seen = f"{last} >= 0" if math.isinf(k_hi) else f"{last} >= t - {int(k_hi)}"
            self.add(f"{v} = {seen}" if isinstance(f, Once) else f"{v} = not ({seen})")
        elif isinstance(f, Since):
            k_lo, k_hi = step_window(f.lo, f.hi, self.dt)
            left, right = self.emit(f.left), self.emit(f.right)
            if k_hi < k_lo:
                self.add(f"{v} = False")
                return v
            failed = self.latest(f"not {left}", 0)  # the latest position where the left operand failed
            witness = self.latest(right, k_lo)  # the latest right at or before t - a
            window = f"{witness} >= 0" if math.isinf(k_hi) else f"{witness} >= t - {int(k_hi)}"
            self.add(f"{v} = {window} and {witness} >= {failed}")
        else:
            raise ValueError(f"{f} is not in the past-time fragment")
        return v


class _RobustCodegen(_PastCodegen):
    """The robustness version: values are floats, ``&``/``|`` are min/max, windows are monotone deques."""

    def emit(self, f: Formula) -> str:
        v = self.var()
        if isinstance(f, Atom):
            self.add(f"{v} = L[{f.name!r}]")  # names are validated identifiers
        elif isinstance(f, Const):
            self.add(f"{v} = {'INF' if f.value else '-INF'}")
        elif isinstance(f, Not):
            self.add(f"{v} = -{self.emit(f.arg)}")
        elif isinstance(f, (And, Or, Implies, Iff)):
            a, b = self.emit(f.left), self.emit(f.right)
            if isinstance(f, And):
                self.add(f"{v} = {a} if {a} <= {b} else {b}")
            elif isinstance(f, Or):
                self.add(f"{v} = {a} if {a} >= {b} else {b}")
            elif isinstance(f, Implies):
                self.add(f"{v} = -{a} if -{a} >= {b} else {b}")
            else:
                self.add(f"{v} = min(max(-{a}, {b}), max({a}, -{b}))")
        elif isinstance(f, Previous):
            x = self.emit(f.arg)
            prev = self.slot("float", -math.inf)
            self.add(f"{v} = {prev}")
            self.add(f"{prev} = {x}")
        elif isinstance(f, (Once, Historically)):
            k_lo, k_hi = step_window(f.lo, f.hi, self.dt)
            maximum = isinstance(f, Once)
            empty = "-INF" if maximum else "INF"
            x = self.emit(f.arg)
            if k_hi < k_lo:
                self.add(f"{v} = {empty}")
                return v
            if k_lo:  # the value entering the window now is the one k_lo steps old
                fifo = self.slot("deque", None)
                x_in = self.var()
                self.add(f"{fifo}.append({x})")
                self.add(f"{x_in} = {fifo}.popleft() if len({fifo}) > {k_lo} else None")
            else:
                x_in = x
            if math.isinf(k_hi):
                acc = self.slot("float", -math.inf if maximum else math.inf)
                better = ">" if maximum else "<"
                self.add(f"if {x_in} is not None and {x_in} {better} {acc}: {acc} = {x_in}")
                self.add(f"{v} = {acc}")
            elif k_hi == k_lo:  # a pure shift
                self.add(f"{v} = {empty} if {x_in} is None else {x_in}")
            else:
                dq = self.slot("deque", None)
                worse = "<=" if maximum else ">="
                self.add(f"if {x_in} is not None:")
                self.add(f"    while {dq} and {dq}[-1][1] {worse} {x_in}: {dq}.pop()")
                self.add(f"    {dq}.append((t - {k_lo}, {x_in}))")
                self.add(f"while {dq} and {dq}[0][0] < t - {int(k_hi)}: {dq}.popleft()")
                self.add(f"{v} = {dq}[0][1] if {dq} else {empty}")
        elif isinstance(f, Since):
            k_lo, k_hi = step_window(f.lo, f.hi, self.dt)
            if k_lo or not math.isinf(k_hi):
                raise ValueError(f"{f}: a bounded or lagged since is not generated")
            left, right = self.emit(f.left), self.emit(f.right)
            acc = self.slot("float", -math.inf)
            self.add(f"{acc} = max({right}, min({left}, {acc}))")
            self.add(f"{v} = {acc}")
        else:
            raise ValueError(f"{f} is not in the past-time fragment")
        return v


# ----------------------------------------------------------------------------------------------------------------
# Future-bounded Boolean formulas as past-time ones with a delay ("pastification")
# ----------------------------------------------------------------------------------------------------------------


def _shift(f: Formula, k: int, dt: float) -> Formula:
    """``f`` k steps ago (``O[k,k] f``; ``f`` itself for k = 0)."""
    return f if k == 0 else Once(f, k * dt, k * dt)


def _existing(body: Formula, h: int, dt: float, absent: bool = False) -> Formula:
    """``body`` (an operand pastified with horizon h) restricted to the steps that stand for trace positions.

    At steps t < h the pastified operand stands for positions before the trace; a past operator must not see
    them: they count as false (``absent=False``, for O, S, Y) or as true (``absent=True``, for H).
    """
    if h == 0:
        return body
    exists = Once(TRUE, h * dt, h * dt)  # true from step h on
    return Or(body, Not(exists)) if absent else And(body, exists)


def _steps(f: Formula, dt: float) -> tuple[int, float]:
    return step_window(f.lo, f.hi, dt)  # type: ignore[attr-defined]


def pastify(f: Formula, step_length: float) -> tuple[Formula, int] | None:
    """(p, d): a past-time formula p whose value at step t is the value of ``f`` at position t - d [steps].

    d is the future horizon of ``f``. ``F[a,b] g`` becomes ``O[d-b-h, d-a-h] g'`` (``g'`` = g pastified with its
    own horizon h), ``G`` likewise ``H``, ``X`` a one-step shift; past operators over future operands are
    shifted by the operands' horizon. Exact for every position t - d >= 0 (the windows never pass the newest
    step). None when ``f`` has a bounded until (not pastified here: it is evaluated by `OnlineFormula`).
    """
    dt = step_length

    def go(g: Formula) -> tuple[Formula, int] | None:
        """g pastified with its own horizon h: (g', h)."""
        if isinstance(g, (Atom, Const)):
            return g, 0
        if isinstance(g, Not):
            inner = go(g.arg)
            return None if inner is None else (Not(inner[0]), inner[1])
        if isinstance(g, (And, Or, Implies, Iff)):
            left, right = go(g.left), go(g.right)
            if left is None or right is None:
                return None
            h = max(left[1], right[1])
            return type(g)(_shift(left[0], h - left[1], dt), _shift(right[0], h - right[1], dt)), h
        if isinstance(g, (Next, Previous)):
            inner = go(g.arg)
            if inner is None:
                return None
            body, h = inner
            if isinstance(g, Next):  # g at t - (h + 1) is the operand at t - h
                return body, h + 1
            if h == 0:
                return Previous(body), 0
            return _shift(_existing(body, h, dt), 1, dt), h  # the operand one step earlier, if that position exists
        if isinstance(g, (BoundedFinally, BoundedGlobally, Once, Historically)):
            k_lo, k_hi = _steps(g, dt)
            if k_hi < k_lo:  # no step in the window: a constant
                return Const(isinstance(g, (BoundedGlobally, Historically))), 0
            inner = go(g.arg)
            if inner is None:
                return None
            body, h = inner
            if isinstance(g, (Once, Historically)):
                hi = math.inf if math.isinf(k_hi) else k_hi * dt
                if isinstance(g, Once):
                    return Once(_existing(body, h, dt), k_lo * dt, hi), h
                return Historically(_existing(body, h, dt, absent=True), k_lo * dt, hi), h
            kind = Once if isinstance(g, BoundedFinally) else Historically
            d = h + int(k_hi)  # positions i + a .. i + b of the operand, seen from t = i + d
            return kind(body, (d - int(k_hi) - h) * dt, (d - k_lo - h) * dt), d
        if isinstance(g, Since):
            k_lo, k_hi = _steps(g, dt)
            if k_hi < k_lo:
                return Const(False), 0
            left, right = go(g.left), go(g.right)
            if left is None or right is None:
                return None
            h = max(left[1], right[1])
            hi = math.inf if math.isinf(k_hi) else k_hi * dt
            witness = _existing(_shift(right[0], h - right[1], dt), h, dt)
            since = Since(_shift(left[0], h - left[1], dt), witness, k_lo * dt, hi)
            return since, h
        return None  # BoundedUntil (and the unbounded operators, excluded by the caller)

    return go(f)


def _past_reach(f: Formula, step_length: float) -> float:
    """How many steps back the value of ``f`` at a position can look (inf for an unbounded past operator)."""
    if isinstance(f, (Atom, Const)):
        return 0.0
    kids = [_past_reach(c, step_length) for c in (getattr(f, "arg", None), getattr(f, "left", None),
                                                   getattr(f, "right", None)) if isinstance(c, Formula)]
    own = max(kids, default=0.0)
    if isinstance(f, Previous):
        return own + 1
    if isinstance(f, (Once, Historically, Since)):
        return own + _steps(f, step_length)[1]
    return own


class DelayedFormula:
    """Values of a future-bounded formula with its delay, from its pastified form (one generated call per step).

    ``push`` returns the value of position ``t - delay`` (None during the first ``delay`` steps); ``flush``
    judges the last ``delay`` positions offline (`ltl.truth_values`, or `ltl.robustness_values` with
    ``robust``) on the steps kept for that (``delay`` plus the formula's past reach; every step when that reach
    is unbounded). Pastification keeps the windows' value sets, so it is exact for the robustness too.
    """

    __slots__ = ("formula", "delay", "atoms", "step_length", "robust", "_past", "_keep", "_recent", "_steps")

    def __init__(self, formula: Formula, step_length: float, *, robust: bool = False) -> None:
        made = pastify(formula, step_length)
        if made is None:
            raise ValueError(f"{formula} has a bounded until: use OnlineFormula")
        past, delay = made
        self.robust = robust
        self.formula = formula
        self.delay: int = delay
        self.atoms: tuple[str, ...] = tuple(sorted(atoms(formula)))
        self.step_length = step_length
        self._past = PastFormula(past, step_length, robust=robust)
        reach = _past_reach(formula, step_length)
        self._keep = None if math.isinf(reach) else delay + int(reach) + 1
        self.reset()

    def reset(self) -> None:
        """Forget every step (a new trace)."""
        self._past.reset()
        self._recent: deque[Mapping[str, Any]] = deque(maxlen=self._keep)
        self._steps = 0

    def push(self, labels: Mapping[str, Any]) -> Any:
        """Add the next step; the value of the position ``delay`` steps back, or None before it exists."""
        self._recent.append(labels)
        value = self._past.push(labels)
        t = self._steps
        self._steps = t + 1
        return None if t < self.delay else value

    def flush(self) -> list[Any]:
        """The last ``delay`` positions (fewer when the trace was shorter), windows cut at the trace's end."""
        from tprl_sumo.ltl import robustness_values, truth_values

        pending = min(self.delay, self._steps)
        if not pending:
            return []
        recent = list(self._recent)
        if self.robust:
            rob = robustness_values(self.formula, recent, step_length=self.step_length)
            return [float(v) for v in rob[len(recent) - pending:]]
        values = truth_values(self.formula, recent, step_length=self.step_length)
        return [bool(v) for v in values[len(recent) - pending:]]
