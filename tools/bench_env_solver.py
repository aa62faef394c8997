"""`tprl bench env`'s World run with every MPC on the given QP solver (the default is DAQP).

    python tools/bench_env_solver.py osqp|daqp [STEPS]

Makes `MPCConfig()` default to the given solver in this process (every driver the bench builds then uses it)
and prints the bench's steps/s, ratio, per-step breakdown and RSS: the two solvers
side by side on the full stack; alternate the two in one run.
"""

from __future__ import annotations

import dataclasses
import json
import sys

from tprl_sumo import scenario
from tprl_sumo.bench.env import bench_env
from tprl_sumo.planning import mpc


def main() -> None:
    solver = sys.argv[1] if len(sys.argv) > 1 else "daqp"
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 20000
    names = [f.name for f in dataclasses.fields(mpc.MPCConfig)]
    defaults = list(mpc.MPCConfig.__init__.__defaults__ or ())
    i = len(defaults) - (len(names) - names.index("solver"))
    defaults[i] = solver
    mpc.MPCConfig.__init__.__defaults__ = tuple(defaults)
    mpc.MPCConfig()  # validates the name
    assert mpc.MPCConfig().solver == solver
    res = bench_env(scenario.load("oval_train"), steps=steps, repeats=3)
    keep = ("sim_steps_per_s", "ratio", "env_sim_steps_per_s", "breakdown_us_per_step", "rss_mb", "peak_rss_mb")
    print(json.dumps({"solver": solver, **{k: res[k] for k in keep}}))


if __name__ == "__main__":
    main()
