"""Golden runs: behaviour must not drift while the stack is made faster (issue 12).

The rule policy drives the oval and the crossroad for 3,000 simulation steps, and a short TPRL PPO training
runs from a fixed seed; the trajectories (every vehicle's pose and speed each step), the driver's commands and
refusals, and the training's metrics.csv (every column but the timings) must equal the recorded ones in
tests/golden/ (positions within 1e-6 m). The references were recorded at commit 5a35a30 (the architecture
step, behaviour-identical to before it) and re-recorded twice: for the MPC posed relative to the car (issue 13:
the same commands, refusals and brakes; positions moved by at most 1.3 mm) and for DAQP as the MPC's default
solver (issue 12: the same commands, refusals, lane changes and brakes; positions moved by at most 1.8 mm;
both in docs/performance.md). Re-record only for a documented behaviour change:

    python tests/test_golden.py --record
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parent / "golden"
STEPS = 3000
MAPS = ("oval_train", "crossroad_test")
TRAIN_STEPS_PER_EPOCH = 2000
TRAIN_EPOCHS = 2


def drive(name: str) -> dict:
    """The rule policy on scenario `name` for STEPS steps: poses [step, vehicle, (x, y, psi, speed)], events."""
    from tprl_sumo import scenario
    from tprl_sumo.planning.driver import PlannerDriver
    from tprl_sumo.planning.policies import RulePolicy
    from tprl_sumo.sim.world import World

    sc = scenario.load(name)
    drivers = {v.id: PlannerDriver(policy=RulePolicy()) for v in sc.egos}
    world = World(sc, drivers)
    ids = [v.id for v in sc.vehicles]
    poses = np.full((STEPS, len(ids), 4), np.nan)
    try:
        world.reset(sc.seed)
        for k in range(STEPS):
            world.step()
            for i, vid in enumerate(ids):
                st = world.states[vid]
                if st.present:
                    poses[k, i] = (st.x, st.y, st.psi, st.speed)
        events = {vid: [[round(e.time, 6), e.kind, str(e.detail)] for e in drv.events] for vid, drv in drivers.items()}
    finally:
        world.close()
    return {"ids": ids, "poses": poses, "events": events}


def train_metrics(out: Path) -> list[dict[str, str]]:
    """metrics.csv of a short seeded TPRL PPO run, without the machine-dependent timing columns."""
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.metrics_log import PLACEMENT_COLUMNS, TIME_COLUMNS
    from tprl_sumo.agents.training import train
    from tprl_sumo.layout import RunDir, read_csv_rows

    cfg = TrainConfig().with_overrides({
        "run.seed": 3, "run.epochs": TRAIN_EPOCHS, "run.steps_per_epoch": TRAIN_STEPS_PER_EPOCH,
        "run.progress": False, "run.tensorboard": False, "env.variant": "tprl", "env.max_episode_time": 30.0})
    train(cfg, out)
    drop = TIME_COLUMNS + PLACEMENT_COLUMNS  # (collector_nodes: where it ran, added after the recording)
    return [{k: v for k, v in row.items() if k not in drop} for row in read_csv_rows(RunDir(out).metrics)]


@pytest.mark.parametrize("name", MAPS)
def test_rule_policy_drive_equals_the_golden_run(name):
    ref = np.load(GOLDEN / f"drive_{name}.npz")
    ref_events = json.loads((GOLDEN / f"drive_{name}_events.json").read_text())
    got = drive(name)
    assert got["ids"] == list(ref["ids"])
    assert got["events"] == ref_events, "commands, refusals, lane changes or brakes changed"
    np.testing.assert_array_equal(np.isnan(got["poses"]), np.isnan(ref["poses"]))  # who is present when
    np.testing.assert_allclose(got["poses"][..., :2], ref["poses"][..., :2], atol=1e-6, rtol=0)
    np.testing.assert_allclose(got["poses"][..., 2:], ref["poses"][..., 2:], atol=1e-6, rtol=0)


def test_tprl_training_equals_the_golden_run(tmp_path):
    with open(GOLDEN / "train_tprl_metrics.csv", newline="") as fh:
        ref = list(csv.DictReader(fh))
    got = train_metrics(tmp_path / "run")
    assert len(got) == len(ref) == TRAIN_EPOCHS
    for g, r in zip(got, ref):
        assert g.keys() == r.keys()
        for k in r:
            if r[k] in ("", g[k]):
                assert g[k] == r[k], k
            else:  # floats printed with repr: equal up to the last bits of a sum
                assert float(g[k]) == pytest.approx(float(r[k]), rel=1e-9, abs=1e-12), k


def _record() -> None:
    import tempfile

    GOLDEN.mkdir(exist_ok=True)
    for name in MAPS:
        got = drive(name)
        np.savez_compressed(GOLDEN / f"drive_{name}.npz", ids=np.array(got["ids"]), poses=got["poses"])
        (GOLDEN / f"drive_{name}_events.json").write_text(json.dumps(got["events"], indent=0))
    with tempfile.TemporaryDirectory() as tmp:
        rows = train_metrics(Path(tmp) / "run")
    with open(GOLDEN / "train_tprl_metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    print(f"recorded {sorted(p.name for p in GOLDEN.iterdir())}")


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(__doc__)
    _record()
