"""`tprl bench ...`: the benchmark modules (tprl_sumo.bench) run and report their keys. No timing assertions."""

from __future__ import annotations

import json
import subprocess
import sys

from tprl_sumo.cli import main


def test_cli_bench_env_json_reports_world_and_env_runs(capsys) -> None:
    assert main(["bench", "env", "--steps", "300", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 300 and out["repeats"] == 1 and out["env_variant"] == "no-skip"
    # the World run (the keys docs/performance.md quotes) and the same rule-policy drive through the env
    # (the World alone: the drivers' poses replayed by drivers that cost nothing, checked to reproduce the drive)
    for key in ("sim_steps_per_s", "bare_sumo_steps_per_s", "ratio", "override_floor_steps_per_s", "ratio_to_floor",
                "world_only_steps_per_s", "world_only_ratio", "per_step_us", "env_sim_steps_per_s", "env_ratio",
                "env_per_step_us", "rss_mb", "peak_rss_mb"):
        assert out[key] > 0, key
    # the floor replays the drive's SUMO writes alone (it checks it reproduced the drive): faster than the drive
    assert out["override_floor_steps_per_s"] > out["sim_steps_per_s"]
    for key in ("override_floor_us", "world_only_us", "sumo_step_us", "driver_us", "mpc_us", "world_rest_us"):
        assert out["breakdown_us_per_step"][key] > 0, key
    for key in ("sumo_step_us", "world_us", "rules_us", "policy_us", "env_rest_us"):
        assert out["env_breakdown_us_per_step"][key] > 0, key
    assert len(out["full_runs"]) == len(out["bare_runs"]) == len(out["env_runs"]) == 1


def test_light_benchmarks_load_neither_torch_nor_sumo() -> None:
    code = ("import sys, tprl_sumo.bench, tprl_sumo.bench.mpc, tprl_sumo.bench.planner, tprl_sumo.bench.rules; "
            "print(sorted(m for m in ('torch', 'torchrl', 'libsumo') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"


def test_bare_sumo_keeps_the_looping_vehicles_on_the_net() -> None:
    """Without the World sliding their 3-edge route windows, the oval's vehicles leave the net within ~5,000
    steps; the bare SUMO run gives them the laps of the run first (and SUMO its control of the egos back), so
    its figure is SUMO driving the scenario, not an empty network."""
    from tprl_sumo import scenario
    from tprl_sumo.bench.sim import bare_sumo_steps_per_s
    from tprl_sumo.planning.driver import PlannerDriver
    from tprl_sumo.sim.world import World

    sc = scenario.load("oval_train")
    world = World(sc, {v.id: PlannerDriver() for v in sc.egos})
    try:
        world.reset_until_departed()
        ids = set(world.traci.vehicle.getIDList())
        for _ in range(8000):  # the plain steps the bare runs used to time
            world.session.step()
        assert set(world.traci.vehicle.getIDList()) < ids
        world.reset_until_departed()
        assert bare_sumo_steps_per_s(world, 8000) > 0
        tv = world.traci.vehicle
        assert set(tv.getIDList()) == ids
        assert all(tv.getSpeedMode(e.id) == 31 for e in sc.egos)  # SUMO drives the ego too
    finally:
        world.close()
