"""Where an MPC solve's time goes: the solver's own C calls against the Python around them.

    python tools/mpc_solver_split.py [--solver osqp|daqp]

Runs `tprl bench mpc`'s closed-loop scenarios with every tracker's solver object wrapped in a timer, and prints
per solve [us]: the whole call (`MPCSolution.solve_ms`), the solver's data update (OSQP: `update_data_vec` +
`update_data_mat` + `warm_start`, which refactorises the KKT matrix when P and A change; DAQP: `update`, which
refactorises the changed Hessian), its `solve`, and the rest (numpy assembly, nominal, Jacobians, fallbacks).
Medians over the solves that reached the solver (each part's own median, so they need not add up exactly).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from tprl_sumo.bench import mpc as bench
from tprl_sumo.planning import mpc

PENDING = [0.0]  # the update time [s] of the solve under way
UPDATES: list[float] = []  # per solve [s]
SOLVES: list[float] = []  # per solve [s]


class _Timed:
    """A solver object whose update and solve calls record their wall time per solve."""

    def __init__(self, inner: Any, update_names: tuple[str, ...]) -> None:
        self._inner, self._update_names = inner, update_names

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._inner, name)
        if name == "solve":
            def solve(*a: Any, **k: Any) -> Any:
                t0 = time.perf_counter()
                try:
                    return attr(*a, **k)
                finally:
                    SOLVES.append(time.perf_counter() - t0)
                    UPDATES.append(PENDING[0])
                    PENDING[0] = 0.0
            return solve
        if name in self._update_names:
            def update(*a: Any, **k: Any) -> Any:
                t0 = time.perf_counter()
                try:
                    return attr(*a, **k)
                finally:
                    PENDING[0] += time.perf_counter() - t0
            return update
        return attr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solver", choices=("osqp", "daqp"), default="daqp")
    args = ap.parse_args()
    init = mpc.MPCTracker.__init__

    def timed_init(self: mpc.MPCTracker, *a: Any, **k: Any) -> None:
        init(self, *a, **k)
        if self._qp is not None:
            self._qp = _Timed(self._qp, ("update",))
        elif self._ext is not None:
            self._ext = _Timed(self._ext, ("update_data_vec", "update_data_mat", "warm_start"))

    mpc.MPCTracker.__init__ = timed_init  # type: ignore[method-assign]
    total: list[float] = []
    solve = mpc.MPCTracker.solve

    def timed_solve(self: mpc.MPCTracker, *a: Any, **k: Any) -> mpc.MPCSolution:
        sol = solve(self, *a, **k)
        total.append(sol.solve_ms * 1e3)
        return sol

    mpc.MPCTracker.solve = timed_solve  # type: ignore[method-assign]
    res = bench.bench_mpc(config=mpc.MPCConfig(solver=args.solver))
    med = {name: statistics.median(xs) * 1e6 for name, xs in (("update", UPDATES), ("solve", SOLVES))}
    whole = statistics.median(total)
    bench_median = res["median_ms"]
    assert isinstance(bench_median, float)
    print(f"solver {args.solver}: {len(total)} solves, {len(SOLVES)} reached the solver; median per solve [us]: "
          f"whole call {whole:.0f}, solver update {med['update']:.0f}, solver solve {med['solve']:.0f}, "
          f"the rest (whole - update - solve) {whole - med['update'] - med['solve']:.0f}; "
          f"bench median {bench_median * 1e3:.0f}")

if __name__ == "__main__":
    main()
