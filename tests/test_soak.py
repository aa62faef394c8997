"""Soak: the [randomize] draw, the FCD checker on real SUMO runs, resume and argument checks, a small soak."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from tprl_sumo import scenario
from tprl_sumo.cli import main
from tprl_sumo.errors import ScenarioError, UserError
from tprl_sumo.evaluation.fcd_check import check_fcd
from tprl_sumo.randomize import draw_episode, episode_seed
from tprl_sumo.sim.world import BumperPose, World

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
OVAL = (ROOT / "scenarios" / "oval_train.toml").read_text()


def _oval(extra: str = "", **top) -> scenario.Scenario:
    """oval_train with its [randomize] table replaced by `extra`."""
    text = OVAL[:OVAL.index("[randomize]")] + extra
    return scenario.loads(text, path="soak.toml", base_dir=ROOT / "scenarios")


# ------------------------------------------------------------------------------------------- the draw
def test_draw_is_a_function_of_seed_and_index() -> None:
    sc = scenario.load("oval_train")
    assert sc.randomize.active
    a = [draw_episode(sc, 5, k) for k in range(6)]
    b = [draw_episode(sc, 5, k) for k in reversed(range(6))][::-1]  # another order: the same draws
    assert [x[0] for x in a] == [x[0] for x in b]
    assert [x[1] for x in a] == [x[1] for x in b]
    assert len({x[0].seed for x in a}) == 6 and all(x[0].seed == episode_seed(5, k) for k, x in enumerate(a))
    assert draw_episode(sc, 6, 0)[0] != a[0][0]
    lanes, speeds = set(), []
    for drawn, record in a:
        for v, base in zip(drawn.vehicles, sc.vehicles):
            lo, hi = sc.randomize.speed_factor
            f = v.desired_speed / base.desired_speed
            assert lo - 1e-9 <= f <= hi + 1e-9 and math.isclose(v.depart_speed, base.depart_speed * f)
            assert max(0.0, base.depart_time - 2.0) - 1e-9 <= v.depart_time <= base.depart_time + 4.0 + 1e-9
            assert v.lane in (0, 1)
            lanes.add(v.lane)
            speeds.append(f)
            assert record["vehicles"][v.id]["lane"] == v.lane
        assert scenario.departure_problems(list(drawn.vehicles)) == []
    assert lanes == {0, 1} and max(speeds) - min(speeds) > 0.05  # it does vary


def test_no_randomize_only_changes_the_seed() -> None:
    sc = scenario.load("oval_train_progress")
    assert not sc.randomize.active
    drawn, record = draw_episode(sc, 1, 3)
    assert drawn == replace(sc, seed=episode_seed(1, 3)) and record["vehicles"] == {}


def test_targets_kept_are_the_first_ones() -> None:
    text = OVAL[:OVAL.index("[randomize]")].replace('[[vehicles]]\nid = "ego"', '''[[vehicles]]
id = "target_b"
route = "loop"
lane = 1
depart_speed = 0.278
desired_speed = 0.278

[[vehicles]]
id = "ego"''') + "[randomize]\ntargets = [0, 2]\n"
    sc = scenario.loads(text, path="t.toml", base_dir=ROOT / "scenarios")
    seen = set()
    for k in range(30):
        drawn, record = draw_episode(sc, 0, k)
        ids = [v.id for v in drawn.targets]
        assert ids == ["target", "target_b"][:record["targets"]]
        assert [v.id for v in drawn.egos] == ["ego"]
        seen.add(record["targets"])
    assert seen == {0, 1, 2}


@pytest.mark.parametrize("table, field, message", [
    ("depart_time = [3.0, 1.0]", "randomize.depart_time", "lo must be <= hi"),
    ("speed_factor = [0.0, 1.2]", "randomize.speed_factor", "both ends must be > 0.0"),
    ("speed_factor = 1.2", "randomize.speed_factor", "must be [lo, hi]"),
    ("lanes = [0, 2]", "randomize.lanes", "lane(s) [2] are not lanes of edge 'south'"),
    ("lanes = []", "randomize.lanes", "non-empty list"),
    ("targets = [0, 2]", "randomize.targets", "at most the 1 target(s)"),
    ("depart = [0.0, 1.0]", "randomize.depart", "unknown key"),
])
def test_randomize_table_is_validated(table: str, field: str, message: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        _oval("[randomize]\n" + table + "\n")
    text = str(exc.value)
    assert f"soak.toml: {field}: " in text and message in text, text


def test_randomize_lanes_beside_a_broken_route() -> None:
    # the lanes are checked on the first edge of drivable routes only: a bad route is its own problem
    text = OVAL.replace('route = "loop"', 'route = ["south", "no_such_edge"]', 1)
    with pytest.raises(ScenarioError) as exc:
        scenario.loads(text, path="soak.toml", base_dir=ROOT / "scenarios")
    assert exc.value.lines() == ["soak.toml: vehicles[0].route[1]: edge 'no_such_edge' is not in the net"]


def test_draws_that_depart_on_top_of_each_other_are_redrawn() -> None:
    # the ego starts 0.5..3.5 s after the target: on the same lane often less than a car length behind it
    text = OVAL[:OVAL.index("[randomize]")].replace("depart_time = 8.0", "depart_time = 2.5")
    sc = scenario.loads(text + "[randomize]\ndepart_time = [-1.0, 1.0]\nlanes = [0, 1]\n", path="t.toml",
                        base_dir=ROOT / "scenarios")
    attempts = [draw_episode(sc, 2, k)[1]["attempt"] for k in range(40)]
    assert max(attempts) >= 1  # some first draws overlapped and were drawn again
    for k in range(40):
        assert scenario.departure_problems(list(draw_episode(sc, 2, k)[0].vehicles)) == []


# -------------------------------------------------------------------------------------- the FCD checker
class _Drift:
    """Test driver: drives straight on along its heading at its desired speed, drifting right by `drift` [m/s]."""

    name = "drift"

    def __init__(self, drift: float) -> None:
        self.drift = drift

    def attach(self, world: World, vid: str) -> None:
        world.traci.vehicle.setSpeedMode(vid, 0)
        world.traci.vehicle.setLaneChangeMode(vid, 0)

    def control(self, world: World, vid: str) -> BumperPose:
        st = world.states[vid]
        dt = world.step_length
        v = st.spec.desired_speed
        fx, fy = st.front_xy
        c, s = math.cos(st.psi), math.sin(st.psi)
        return BumperPose(fx + v * dt * c + self.drift * dt * s, fy + v * dt * s - self.drift * dt * c, st.psi, v)


def _run(sc: scenario.Scenario, drivers: dict, steps: int, fcd: Path) -> World:
    world = World(sc, drivers, fcd_file=str(fcd))
    try:
        world.reset(sc.seed)
        for _ in range(steps):
            world.step()
    finally:
        world.close()
    return world


def _sizes(sc: scenario.Scenario) -> dict[str, tuple[float, float]]:
    return {v.id: (v.length, v.width) for v in sc.vehicles}


def test_fcd_checker_finds_a_real_rear_end_collision(tmp_path: Path) -> None:
    from tprl_sumo.sim.drivers import LaneKeepOverride

    sc = scenario.load("oval_train")  # the ego, twice as fast, rams the target: nothing brakes for it
    world = _run(sc, {"ego": LaneKeepOverride(speed=0.556)}, 1500, tmp_path / "fcd.xml")
    assert world.collisions, "the scripted ego must hit the target"
    rep = check_fcd(tmp_path / "fcd.xml", sc.net_file, _sizes(sc))
    assert rep.steps == 1500  # one FCD timestep per simulation step
    assert len(rep.collisions) >= 1 and {rep.collisions[0]["a"], rep.collisions[0]["b"]} == {"ego", "target"}
    assert abs(rep.collisions[0]["time"] - world.collisions[0].time) <= 2 * sc.step_length + 1e-9
    assert rep.overlap_steps > 0 and rep.collisions[0]["overlap_m2"] > 0
    assert rep.offroad_total == 0


def test_fcd_checker_no_collision_when_sumo_drives(tmp_path: Path) -> None:
    sc = scenario.load("oval_train")  # SUMO's car following keeps the ego behind the target
    world = _run(sc, {}, 1500, tmp_path / "fcd.xml")
    assert not world.collisions
    rep = check_fcd(tmp_path / "fcd.xml", sc.net_file, _sizes(sc))
    assert rep.collisions == [] and rep.overlap_steps == 0 and rep.offroad_total == 0


def test_fcd_checker_finds_off_road_steps(tmp_path: Path) -> None:
    sc = scenario.load("oval_train")
    # the ego drifts right off the outer lane at 0.1 m/s; lane 0's outer edge is 0.25 m from its centre
    _run(sc, {"ego": _Drift(0.1)}, 800, tmp_path / "fcd.xml")
    rep = check_fcd(tmp_path / "fcd.xml", sc.net_file, _sizes(sc))
    off = rep.offroad_steps.get("ego", 0)
    assert off > 100 and "target" not in rep.offroad_steps
    # the first off-road step: on a straight the outer corner needs (0.25 - 0.125 + 0.01) / 0.1 = 1.35 s of
    # drift after the ego's departure at 8 s; it departs with its rear half still on the west curve, where the
    # straight rectangle already reaches ~0.045 m outwards, so about 0.45 s less
    assert 8.0 + 0.7 <= rep.first_offroad["ego"] <= 8.0 + 1.35 + 1e-9
    with pytest.raises(ValueError, match="no \\(length, width\\)"):
        check_fcd(tmp_path / "fcd.xml", sc.net_file, {"target": (0.5, 0.25)})


# ------------------------------------------------------------------------------------- the soak command
def _soak_args(out: Path, *extra: str, scenario_arg: str = "oval_train") -> list[str]:
    return ["soak", scenario_arg, "--episodes", "2", "--seed", "4", "--out", str(out), "--laps", "1",
            "--no-progress", *extra]


def test_soak_resumes_and_refuses_other_arguments(tmp_path: Path, capsys) -> None:
    out = tmp_path / "soak"
    assert main(_soak_args(out)) == 0
    res = json.loads((out / "soak.json").read_text())
    assert res["complete"] and res["episodes_done"] == 2 and res["episodes_unsafe"] == 0
    assert [e["seed"] for e in res["episodes"]] == [episode_seed(4, 0), episode_seed(4, 1)]
    for key in ("collisions", "fcd_collisions", "offroad_steps", "teleports", "sumo_collisions",
                "sumo_unconfirmed_collisions", "emergency_brakes", "sumo_offnet_steps", "rule_compliance_min"):
        assert key in res["totals"] and (key == "rule_compliance_min" or all(key in e for e in res["episodes"]))
    assert res["totals"]["laps_completed"] == 2
    assert not (out / "episodes" / "00000").exists()  # safe episodes keep only their result
    table = subprocess.run([sys.executable, str(ROOT / "tools" / "soak_table.py"), str(out)], capture_output=True,
                           text=True, check=True).stdout.splitlines()  # the docs' table row of this soak
    assert len(table) == 3 and table[2].startswith("| `oval_train` | 2 of 2 | 2 | ")
    assert table[0].count("|") == table[1].count("|") == table[2].count("|")
    stamp = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    capsys.readouterr()
    # the same command again: nothing re-run
    assert main(_soak_args(out)) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")} == stamp
    # a lost result is run again, and only that one
    (out / "episodes" / "00001.json").unlink()
    assert main(_soak_args(out)) == 0
    assert (out / "episodes" / "00000.json").stat().st_mtime_ns == stamp["00000.json"]
    again = json.loads((out / "soak.json").read_text())
    assert [e["seed"] for e in again["episodes"]] == [e["seed"] for e in res["episodes"]]
    assert again["episodes"][1]["sim_steps"] == res["episodes"][1]["sim_steps"]  # deterministic
    capsys.readouterr()
    # other arguments in the same directory: exit 2 naming the fields, nothing run
    assert main(["soak", "oval_train", "--episodes", "3", "--seed", "5", "--out", str(out), "--laps", "1",
                 "--no-progress", "--policy", "keep"]) == 2
    err = capsys.readouterr().err
    assert "episodes: 2 there, 3 now" in err and "seed: 4 there, 5 now" in err and "policy: 'rule' there" in err
    assert "laps" not in err.split("(")[1].split(")")[0]


def test_soak_bad_arguments_exit_2(tmp_path: Path, capsys) -> None:
    assert main(_soak_args(tmp_path / "a", "--policy", str(tmp_path / "no_run"))) == 2
    assert "no such run directory" in capsys.readouterr().err
    assert main(_soak_args(tmp_path / "b", scenario_arg="no_such_scenario")) == 2
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "x").write_text("x")
    assert main(_soak_args(tmp_path / "c")) == 2
    assert "not a soak directory" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_unsafe_episode_is_kept_for_replay_and_exit_1(tmp_path: Path, capsys) -> None:
    # 2 m long cars on the oval's 0.5 m lanes pass validation (they are narrower than the lanes), but a 2 m
    # rectangle along the ego's heading cannot stay inside a lane of 2.75 m radius: its outer corners stick out
    # ~0.16 m (sqrt((2.75 + 0.2)^2 + 1^2) - 3.0) on every curve, a real off-road footprint in SUMO's FCD
    d = tomllib.loads(OVAL[:OVAL.index("[randomize]")])
    for v in d["vehicles"]:
        v.update(length=2.0, wheelbase=1.3, width=0.4)
    import tomli_w

    f = tmp_path / "long_cars.toml"
    f.write_text(tomli_w.dumps(d))
    out = tmp_path / "soak"
    code = main(["soak", str(f), "--episodes", "1", "--seed", "0", "--out", str(out), "--laps", "1",
                 "--no-progress", "--policy", "keep"])
    res = json.loads((out / "soak.json").read_text())
    ep = res["episodes"][0]
    assert ep["offroad_by_vehicle"].get("ego", 0) > 100 and ep["unsafe"] == ["offroad_steps"]
    assert code == 1 and res["episodes_unsafe"] == 1
    assert "unsafe episode 0" in capsys.readouterr().out
    kept = out / "episodes" / "00000"
    assert res["unsafe_episodes"][0]["dir"] == "episodes/00000" and (kept / "recording" / "fcd.xml").is_file()
    drawn = scenario.load(kept / "scenario.toml")  # the drawn scenario, loadable to rerun the episode
    assert drawn.seed == ep["seed"] == res["unsafe_episodes"][0]["seed"]
    assert [v.length for v in drawn.vehicles] == [2.0, 2.0]
    # the kept episode exports as a replay bundle, and its rerun command drives it again step for step
    assert main(["replay", "export", str(kept), "--out", str(tmp_path / "bundle")]) == 0
    assert (tmp_path / "bundle" / "bundle.json").is_file()
    rerun = res["unsafe_episodes"][0]["rerun"].split()
    assert rerun[:2] == ["tprl", "evaluate"] and rerun[-2:] == ["--out", "EVAL_DIR"]
    assert main([*rerun[1:-1], str(tmp_path / "again"), "--json"]) == 0
    assert (tmp_path / "again" / "trace.csv").read_bytes() == (kept / "trace.csv").read_bytes()


def test_an_episode_that_runs_out_of_time_is_listed_as_incomplete_not_unsafe(tmp_path: Path, capsys) -> None:
    f = tmp_path / "short.toml"
    f.write_text(OVAL.replace("max_time = 900.0", "max_time = 60.0", 1))  # one oval lap takes about 80 s
    out = tmp_path / "soak"
    assert main(["soak", str(f), "--episodes", "1", "--seed", "0", "--out", str(out), "--laps", "1",
                 "--no-progress"]) == 0
    res = json.loads((out / "soak.json").read_text())
    assert res["episodes_unsafe"] == 0 and res["episodes_incomplete"] == 1
    inc = res["incomplete_episodes"][0]
    assert (inc["episode"], inc["laps_completed"], inc["laps_expected"]) == (0, 0, 1)
    assert inc["seed"] == res["episodes"][0]["seed"]
    assert "incomplete episode 0" in capsys.readouterr().out
    assert main(_soak_args(tmp_path / "full")) == 0  # complete episodes are not listed
    assert json.loads((tmp_path / "full" / "soak.json").read_text())["incomplete_episodes"] == []


@pytest.mark.slow
def test_small_soak_on_both_maps_with_workers(tmp_path: Path) -> None:
    for name in ("oval_train", "crossroad_test"):
        out = tmp_path / name
        code = main(["soak", name, "--episodes", "4", "--seed", "1", "--out", str(out), "--laps", "1",
                     "--workers", "2", "--no-progress"])
        res = json.loads((out / "soak.json").read_text())
        assert res["complete"] and res["episodes_done"] == 4
        assert code == (1 if res["episodes_unsafe"] else 0)
        assert res["totals"]["collisions"] == 0 and res["totals"]["fcd_collisions"] == 0
        assert res["totals"]["offroad_steps"] == 0 and res["totals"]["teleports"] == 0
        assert (out / "logs" / "worker_0.log").is_file() and (out / "logs" / "worker_1.log").is_file()
        assert [e["episode"] for e in res["episodes"]] == [0, 1, 2, 3]
        assert len({e["seed"] for e in res["episodes"]}) == 4


def _comparable(res: dict) -> dict:
    """soak.json without its timings (what a local and a Ray soak of the same arguments must share)."""
    drop = {"wall_time_s"}
    return {**{k: v for k, v in res.items() if k != "episode_wall_time_s"},
            "episodes": [{k: v for k, v in e.items() if k not in drop} for e in res["episodes"]]}


def _files(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in (out / "episodes").rglob("*"))


def _driver_after_its_first_episode(cmd: list[str], out: Path):
    """`cmd` (a soak) started as a process, returned once its first episode result is in `out`."""
    import subprocess
    import time

    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not list((out / "episodes").glob("*.json")):
            assert driver.poll() is None, f"the soak ended (status {driver.returncode}) before an episode"
            assert time.monotonic() - t0 < 240, "no episode finished in 240 s"
            time.sleep(0.2)
    except BaseException:
        driver.kill()
        driver.wait()
        raise
    return driver


@pytest.mark.slow
def test_soak_on_ray_equals_the_local_run_and_resumes_after_the_driver_is_killed(ray_cluster, tmp_path: Path) -> None:
    """3 one-lap episodes on the oval as Ray tasks on the 2-node cluster, the driver SIGKILLed once the first
    has finished; the same soak again finishes the rest without rerunning it, and soak.json (but for the
    timings) and the episode files equal those of the local soak."""

    from tprl_sumo.evaluation.soak import soak

    args = dict(scenario="oval_train", episodes=3, seed=3, laps=1, progress=False)
    local = soak(out=tmp_path / "local", **args)
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "tprl_sumo.cli", "soak", "oval_train", "--episodes", "3", "--seed", "3", "--laps",
           "1", "--out", str(out), "--ray", ray_cluster.address, "--no-progress"]
    driver = _driver_after_its_first_episode(cmd, out)
    driver.kill()
    driver.wait()
    first = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert 1 <= len(first) < 3
    res = soak(out=out, ray_address=ray_cluster.address, **args)
    assert {n: (out / "episodes" / n).stat().st_mtime_ns for n in first} == first  # not run again
    assert res["complete"] and _comparable(res) == _comparable(local)
    assert json.loads((out / "soak.json").read_text()) == res
    assert _files(out) == _files(tmp_path / "local")
    logs = [p.read_text() for p in (out / "logs").glob("chunk_*.log")]
    ran_on = {line.split()[-1] for text in logs for line in text.splitlines() if line.startswith("ray node ")}
    assert len(ran_on) == 2  # both nodes ran episodes


@pytest.mark.slow
def test_soak_episodes_lost_with_a_node_are_run_again_elsewhere(ray_cluster, tmp_path: Path) -> None:
    """A third node joins; once a soak task has started on it, the node is removed (no drain). Its run of
    episodes is retried on the other nodes and soak.json equals the local run's but for the timings."""
    import threading
    import time

    from tprl_sumo.evaluation.soak import soak

    args = dict(scenario="oval_train", episodes=4, seed=5, laps=1, progress=False)
    local = soak(out=tmp_path / "local", **args)
    cluster = ray_cluster
    node = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    out = tmp_path / "ray"
    seen: dict = {}

    def remove_when_a_task_runs_there() -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 240:
            for log in (out / "logs").glob("chunk_*.log") if (out / "logs").is_dir() else []:
                if f"ray node {node.node_id}" in log.read_text():
                    time.sleep(2.0)  # its child process is starting its episode
                    seen["log"] = log
                    cluster.remove_node(node, allow_graceful=False)
                    return
            time.sleep(0.1)

    remover = threading.Thread(target=remove_when_a_task_runs_there)
    remover.start()
    try:
        res = soak(out=out, ray_address=cluster.address, **args)
    finally:
        remover.join()
        if node in cluster.worker_nodes:
            cluster.remove_node(node)
    assert "log" in seen, "no soak task ran on the added node"
    assert "job lost" in seen["log"].read_text()  # the driver saw the task lost, and ran it again
    assert res["complete"] and _comparable(res) == _comparable(local)
    assert _files(out) == _files(tmp_path / "local")


def _spawned_children(pid: int) -> list[int]:
    """The multiprocessing-spawned children of process `pid` (its soak workers)."""
    kids = [int(c) for t in Path(f"/proc/{pid}/task").iterdir() for c in (t / "children").read_text().split()]
    return [k for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


def _alive(pid: int) -> bool:
    try:
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the workers' parent-death signal is Linux's")
def test_local_soak_workers_end_with_a_killed_driver_and_the_soak_resumes(tmp_path: Path) -> None:
    """A local soak's worker processes must not outlive a SIGKILLed driver: they would run the episodes its
    resume runs again, at the same time, into the same files."""
    import time

    out = tmp_path / "soak"
    cmd = [sys.executable, "-m", "tprl_sumo.cli", "soak", "oval_train", "--episodes", "4", "--seed", "3", "--laps",
           "1", "--out", str(out), "--workers", "2", "--no-progress"]
    driver = _driver_after_its_first_episode(cmd, out)
    try:
        workers = _spawned_children(driver.pid)
    finally:
        driver.kill()
        driver.wait()
    assert len(workers) == 2
    t0 = time.monotonic()
    while any(_alive(w) for w in workers) and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "a soak worker outlived its killed driver"
    first = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert main(cmd[3:]) == 0
    res = json.loads((out / "soak.json").read_text())
    assert res["complete"] and [e["episode"] for e in res["episodes"]] == [0, 1, 2, 3]
    assert {n: (out / "episodes" / n).stat().st_mtime_ns for n in first} == first


def test_soak_ray_arguments_are_checked(tmp_path: Path, capsys) -> None:
    assert main(_soak_args(tmp_path / "a", "--cpus-per-job", "2")) == 2
    assert "--cpus-per-job 2.0: only with --ray" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def test_soak_config_rejects_bad_numbers() -> None:
    from tprl_sumo.evaluation.soak import SoakConfig

    with pytest.raises(UserError, match="--episodes"):
        SoakConfig.make("oval_train", 0, 1, "rule", None)
    with pytest.raises(UserError, match="--laps"):
        SoakConfig.make("oval_train", 1, 1, "rule", 0)


def test_soak_with_a_trained_run_directory(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["train", "--scenario", "oval_train", "--algo", "ppo", "--variant", "tprl", "--seed", "0",
                 "--epochs", "1", "--steps-per-epoch", "1500", "--out", str(run), "--no-progress"]) == 0
    out = tmp_path / "soak"
    code = main(["soak", "oval_train", "--episodes", "1", "--seed", "2", "--out", str(out), "--laps", "1",
                 "--policy", str(run), "--no-progress"])
    res = json.loads((out / "soak.json").read_text())
    assert res["config"]["policy"] == str(run.resolve()) and res["episodes_done"] == 1
    assert code == (1 if res["episodes_unsafe"] else 0)
    ep = res["episodes"][0]
    assert ep["error"] is None and ep["sim_steps"] > 0 and ep["laps_completed"] == 1
