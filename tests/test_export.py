"""`tprl export`: a PPO run (oval, model cars) and a DDQN run (highway ring, full-size cars: every divisor differs
from the model car's) exported to ONNX and TorchScript, checked on 1,000 observations of a real SUMO rollout of
each training scenario: the exported graph fed the raw SI observation acts as torch does (onnxruntime and
torch.jit.load), and as the trained policy does on the env's own scaled observation; the sidecar; CLI errors."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.policy import load_policy, source_build
from tprl_sumo.bridge import export as export_mod
from tprl_sumo.bridge.export import OUTPUT_NAMES, export_module, export_policy, sidecar_path, training_scaling
from tprl_sumo.cli import main
from tprl_sumo.envs.core import make_parallel_env
from tprl_sumo.errors import UserError

ort = pytest.importorskip("onnxruntime", reason="onnxruntime is a test dependency (pip install -e '.[test]')")

N_OBS = 1000
TINY = ["--epochs", "1", "--steps-per-epoch", "600", "--max-episode-time", "20", "--no-progress"]
RUNS = {"ppo": ("oval_train", 1), "ddqn": ("highway_ring", 2)}


def rollout(scenario: str, n: int, seed: int = 0, every: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(raw SI observations, the env's scaled ones) of the ego: n steps of a seeded random policy (no-skip, so
    it changes lanes), every `every`-th simulation step, episodes restarted as they end."""
    env = make_parallel_env(scenario, variant="no-skip")
    rng = np.random.default_rng(seed)
    si, scaled = [], []
    try:
        obs, infos = env.reset(seed=seed)
        steps = 0
        while len(si) < n:
            obs, _, _, _, infos = env.step({a: int(rng.integers(3)) for a in env.agents})
            steps += 1
            ego = env.possible_agents[0]
            if ego in obs and infos[ego]["active"] and steps % every == 0:
                si.append(np.asarray(infos[ego]["obs_si"], dtype=np.float32))
                scaled.append(np.asarray(obs[ego], dtype=np.float32))
            if not env.agents:
                obs, infos = env.reset(seed=seed + steps)
    finally:
        env.close()
    return np.stack(si), np.stack(scaled)


def redraw_weights(run: Path, out: Path, seed: int) -> Path:
    """A copy of a run whose policy net is redrawn with larger weights (seeded): a tiny run's policy is close to
    its initialisation and picks one action on every observation of the rollout; these pick several."""
    shutil.copytree(run, out)
    rec = torch.load(out / "policy.pt", weights_only=True)
    gen = torch.Generator().manual_seed(seed)
    rec["state_dict"] = {k: torch.randn(v.shape, generator=gen) * (3.0 / v.shape[-1] ** 0.5 if v.ndim == 2 else 0.5)
                         for k, v in rec["state_dict"].items()}
    torch.save(rec, out / "policy.pt")
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """One tiny training run per algorithm (a real policy.pt with its config and summary), and each with its
    weights redrawn (`<algo>-varied`)."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for algo, (scenario, seed) in RUNS.items():
        run = root / algo
        assert main(["train", "--scenario", scenario, "--algo", algo, "--variant", "tprl", "--seed", str(seed),
                     "--out", str(run), *TINY]) == 0
        out[algo] = run
        out[f"{algo}-varied"] = redraw_weights(run, root / f"{algo}-varied", seed)
    return out


@pytest.fixture(scope="module")
def observations() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {algo: rollout(scenario, N_OBS) for algo, (scenario, _) in RUNS.items()}


@pytest.fixture(scope="module")
def exported(runs, tmp_path_factory) -> dict[tuple[str, str], Path]:
    root = tmp_path_factory.mktemp("exported")
    out = {}
    for name, run in runs.items():
        for fmt, suffix in (("onnx", ".onnx"), ("torchscript", ".pt")):
            out[name, fmt] = export_policy(run, fmt, root / f"{name}{suffix}").model
    return out


POLICIES = ["ppo", "ddqn", "ppo-varied", "ddqn-varied"]


def _torch_reference(run: Path, obs_si: np.ndarray) -> list[np.ndarray]:
    pol = load_policy(run)
    sc = scenario_mod.load(scenario_mod.resolve_path(pol.config["env"]["scenario"]))
    module = export_module(pol, training_scaling(pol, sc))
    with torch.no_grad():
        return [t.numpy() for t in module(torch.from_numpy(obs_si))]


def _assert_parity(got: list[np.ndarray], want: list[np.ndarray]) -> None:
    probs, action, scores = (np.asarray(g) for g in got)
    assert probs.shape == want[0].shape and probs.dtype == np.float32
    assert action.shape == want[1].shape and action.dtype == np.int64
    assert np.array_equal(action, want[1])
    np.testing.assert_allclose(probs, want[0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(scores, want[2], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", POLICIES)
def test_onnxruntime_acts_as_torch_on_a_real_rollout(name, runs, observations, exported):
    obs_si, _ = observations[name.split("-")[0]]
    assert obs_si.shape == (N_OBS, 5)
    want = _torch_reference(runs[name], obs_si)
    if name.endswith("-varied"):  # the redrawn nets decide differently across the rollout: argmax is tested
        assert len(np.unique(want[1])) >= 2, np.bincount(want[1], minlength=3)
    sess = ort.InferenceSession(str(exported[name, "onnx"]), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert [o.name for o in sess.get_outputs()] == list(OUTPUT_NAMES)
    _assert_parity(sess.run(None, {"obs": obs_si}), want)
    # the batch dimension is dynamic: one observation, and an odd batch, give the same rows
    for rows in (slice(0, 1), slice(3, 10)):
        _assert_parity(sess.run(None, {"obs": obs_si[rows]}), [w[rows] for w in want])


@pytest.mark.parametrize("name", POLICIES)
def test_torchscript_acts_as_torch_on_a_real_rollout(name, runs, observations, exported):
    obs_si, _ = observations[name.split("-")[0]]
    want = _torch_reference(runs[name], obs_si)
    loaded = torch.jit.load(str(exported[name, "torchscript"]))
    with torch.no_grad():
        _assert_parity([t.numpy() for t in loaded(torch.from_numpy(obs_si))], want)
        _assert_parity([t.numpy() for t in loaded(torch.from_numpy(obs_si[:1]))], [w[:1] for w in want])


@pytest.mark.parametrize("name", POLICIES)
def test_the_folded_scaling_is_the_one_the_policy_saw_in_training(name, runs, observations, exported):
    """The raw observation through the export = the trained policy on the env's own scaled observation."""
    algo = name.split("-")[0]
    obs_si, obs_scaled = observations[algo]
    pol = load_policy(runs[name])
    scores = pol.logits(obs_scaled)
    sess = ort.InferenceSession(str(exported[name, "onnx"]), providers=["CPUExecutionProvider"])
    probs, action, got_scores = sess.run(None, {"obs": obs_si})
    np.testing.assert_allclose(got_scores, scores, rtol=1e-5, atol=1e-5)
    assert np.array_equal(action, pol.act_batch(obs_scaled))
    if algo == "ppo":
        z = np.exp(scores - scores.max(-1, keepdims=True))
        np.testing.assert_allclose(probs, z / z.sum(-1, keepdims=True), atol=1e-5)
    else:  # epsilon-greedy at eps_end: what LoadedPolicy.sample draws from
        eps = pol.config["ddqn"]["eps_end"]
        expect = np.full_like(probs, eps / 3)
        expect[np.arange(len(expect)), action] += 1 - eps
        np.testing.assert_allclose(probs, expect, atol=1e-6)
    # the rollout covers more than one lane (lane changes) and the divisors are not all 1
    assert np.ptp(obs_si[:, 2]) > 0.25 * obs_si[:, 2].max()
    assert not np.allclose(obs_si, obs_scaled)


def test_sidecar_describes_the_model(runs, exported):
    meta = json.loads(sidecar_path(exported["ddqn", "onnx"]).read_text())
    assert (meta["format"], meta["model_file"], meta["model_format"], meta["onnx_opset"]) == \
        ("tprl-policy-export", "ddqn.onnx", "onnx", export_mod.ONNX_OPSET)
    assert meta["input"]["names"] == ["r_s", "r_d", "d_l", "d_r", "v"]
    assert meta["input"]["units"] == ["m", "m", "m", "m", "m/s"]
    assert meta["input"]["shape"] == ["batch", 5]
    sc = meta["scaling"]
    # the highway ring's ego: 25 m/s in 3.5 m lanes; the 10 m model-car sensing range x 25 / 0.556
    assert sc["lane_width_m"] == pytest.approx(3.5) and sc["desired_speed_m_s"] == 25.0
    assert sc["sensing_range_m"] == pytest.approx(10.0 * 25.0 / 0.556)
    assert sc["divisors"] == pytest.approx([10.0 * 25.0 / 0.556, 3.5, 3.5, 3.5, 25.0])
    assert sc["divided_by"] == ["sensing_range", "lane_width", "lane_width", "lane_width", "desired_speed"]
    assert sc["ego"] == "ego" and sc["randomized_speed_factor"] is None
    assert meta["actions"] == {"0": "stay", "1": "left", "2": "right"}
    assert [o["name"] for o in meta["outputs"]] == ["probs", "action", "scores"]
    assert "Q values" in meta["outputs"][2]["meaning"] and "epsilon-greedy" in meta["outputs"][0]["meaning"]
    assert meta["policy"]["algo"] == "ddqn" and meta["policy"]["ddqn_eps_end"] == 0.05
    trained = meta["trained"]
    assert trained["scenario"] == "highway_ring" and trained["seed"] == 2
    file_sha = hashlib.sha256(Path(trained["scenario_file"]).read_bytes()).hexdigest()
    assert trained["scenario_sha256"] == file_sha and trained["scenario_verified"] is True
    build = source_build()
    assert (trained["commit"], trained["commit_dirty"], trained["tprl_sumo"]) == \
        (build["commit"], build["dirty"], build["tprl_sumo"])
    ts = json.loads(sidecar_path(exported["ppo", "torchscript"]).read_text())
    assert (ts["model_format"], ts["onnx_opset"], ts["policy"]["algo"]) == ("torchscript", None, "ppo")
    assert ts["scaling"]["divisors"] == pytest.approx([10.0, 0.5, 0.5, 0.5, 0.556])
    assert "softmax" in ts["outputs"][0]["meaning"]


def test_egos_scaled_differently_need_ego(runs):
    pol = load_policy(runs["ppo"])
    sc = scenario_mod.load("oval_two_egos")
    assert training_scaling(pol, sc).ego == sc.egos[0].id  # the same vehicle twice: no choice to make
    fast = replace(sc.egos[1], desired_speed=2 * sc.egos[1].desired_speed)
    sc2 = replace(sc, vehicles=tuple(fast if v.id == fast.id else v for v in sc.vehicles))
    with pytest.raises(UserError, match="--ego: the egos of 'oval_two_egos' were scaled differently"):
        training_scaling(pol, sc2)
    chosen = training_scaling(pol, sc2, ego=fast.id)
    assert chosen.divisors[4] == fast.desired_speed
    assert chosen.divisors[0] == pytest.approx(10.0 * fast.desired_speed / 0.556)
    with pytest.raises(UserError, match="--ego: scenario 'oval_two_egos' has no ego 'nobody'"):
        training_scaling(pol, sc2, ego="nobody")
    randomized = replace(pol, config={**pol.config, "env": {**pol.config["env"], "randomize": True}})
    assert training_scaling(randomized, scenario_mod.load("oval_train")).randomized_speed_factor == (0.8, 1.2)


def test_a_scenario_file_edited_since_training_is_refused(runs, tmp_path):
    run = shutil.copytree(runs["ppo"], tmp_path / "run")
    rec = torch.load(run / "policy.pt", weights_only=True)
    assert rec["scenario_sha256"] == hashlib.sha256(Path(rec["config"]["env"]["scenario"]).read_bytes()).hexdigest()
    rec["scenario_sha256"] = "0" * 64  # as if the file had been edited after training
    torch.save(rec, run / "policy.pt")
    with pytest.raises(UserError, match=r"env.scenario: .*oval_train.toml is not the file .* was trained on"):
        export_policy(run, "torchscript", tmp_path / "m.pt")
    with pytest.raises(UserError, match=r"--scenario: .*oval_train.toml is not the file"):
        export_policy(run, "torchscript", tmp_path / "m.pt", scenario="oval_train")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_extended_observation_exports_with_its_eleven_divisors(tmp_path):
    """A policy on the extended observation (+ r_s, r_d, relative speed of the 2 nearest vehicles): the divisors
    are the env's own (a short rollout divides by them) and the export takes 11 values."""
    from tprl_sumo.agents.config import TrainConfig
    from tprl_sumo.agents.policy import build_mlp, policy_record

    cfg = TrainConfig().with_overrides({"env.scenario": "oval_train", "env.observation": "extended"})
    torch.manual_seed(0)
    rec = policy_record(build_mlp(11, 3, [16], "tanh"), algo="ppo", variant="tprl", scenario="oval_train",
                        obs_size=11, rule_names=["R1", "R2"], hidden=[16], activation="tanh", epoch=0,
                        config=cfg.to_dict())
    torch.save(rec, tmp_path / "policy.pt")
    res = export_policy(tmp_path / "policy.pt", "torchscript", tmp_path / "ext.pt")
    names = res.meta["input"]["names"]
    assert names[5:8] == ["near1_r_s", "near1_r_d", "near1_dv"] and len(names) == 11
    assert res.meta["input"]["units"][5:8] == ["m", "m", "m/s"]
    divisors = np.asarray(res.meta["scaling"]["divisors"])
    env = make_parallel_env("oval_train", variant="no-skip", observation="extended")
    try:
        obs, infos = env.reset(seed=0)
        for _ in range(50):
            obs, _, _, _, infos = env.step({a: 0 for a in env.agents})
        si, scaled = np.asarray(infos["ego"]["obs_si"], np.float64), np.asarray(obs["ego"], np.float64)
    finally:
        env.close()
    nz = scaled != 0
    assert nz.sum() >= 8
    np.testing.assert_allclose(si[nz] / scaled[nz], divisors[nz], rtol=1e-6)
    with torch.no_grad():
        probs, action, _ = torch.jit.load(str(res.model))(torch.from_numpy(si[None].astype(np.float32)))
    assert probs.shape == (1, 3) and int(action[0]) == int(np.argmax(load_policy(tmp_path).logits(scaled)))


def test_the_bridge_package_exports_resolve():
    import tprl_sumo.bridge as bridge

    for name in bridge.__all__:
        assert getattr(bridge, name) is not None, name


# ----------------------------------------------------------------------------------------------- errors
def _exit(argv: list[str], capsys) -> tuple[int, str]:
    rc = main(argv)
    return rc, capsys.readouterr().err


def test_cli_export_and_its_errors(runs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    model = out / "p.onnx"
    assert main(["export", str(runs["ppo"]), "--format", "torchscript", "--out", str(model)]) == 0
    printed = capsys.readouterr().out
    assert "r_s [m]" in printed and "0 stay, 1 left, 2 right" in printed
    assert sorted(p.name for p in out.iterdir()) == ["p.onnx", "p.onnx.json"]
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    cases = [
        (["export", str(tmp_path / "nope"), "--format", "onnx", "--out", str(model)],
         "RUN_DIR_OR_CHECKPOINT: .*nope does not exist"),
        (["export", str(out), "--format", "onnx", "--out", str(tmp_path / "x.onnx")], "holds neither policy.pt"),
        (["export", str(out / "p.onnx.json"), "--format", "onnx", "--out", str(tmp_path / "x.onnx")],
         "not a readable policy or checkpoint"),
        (["export", str(runs["ppo"]), "--format", "onnx", "--out", str(model)], r"p\.onnx exists; pass --force"),
        (["export", str(runs["ppo"]), "--format", "onnx", "--out", str(out)], "--out: .* is a directory"),
        (["export", str(runs["ppo"]), "--format", "onnx", "--out", str(out / "p.onnx.json" / "m.onnx")],
         "--out: cannot create the directory"),
        (["export", str(runs["ppo"]), "--format", "onnx", "--out", str(runs["ppo"] / "policy.pt"), "--force"],
         "--out: .*policy.pt is the policy file being exported"),
        (["export", str(runs["ppo"]), "--format", "onnx", "--out", str(tmp_path / "y.onnx"), "--opset", "9"],
         "--opset"),
        (["export", str(runs["ppo"]), "--format", "onnx", "--out", str(tmp_path / "y.onnx"), "--scenario",
          "crossroad_test"], "--scenario: .* is scenario 'crossroad_test', but .* was trained on 'oval_train'"),
    ]
    for argv, message in cases:
        rc, err = _exit(argv, capsys)
        assert rc == 2, argv
        assert err.startswith("tprl: error: ") and re.search(message, err), (argv, err)
    # a run that has not finished an epoch yet: config and metrics, no policy
    early = tmp_path / "early"
    early.mkdir()
    for f in ("config.toml", "metrics.csv"):
        (early / f).write_bytes((runs["ppo"] / f).read_bytes())
    rc, err = _exit(["export", str(early), "--format", "onnx", "--out", str(tmp_path / "e.onnx")], capsys)
    assert rc == 2 and "holds neither policy.pt nor checkpoints/latest.pt" in err
    # an unknown format: argparse's usage error (exit 2); the library says the same
    with pytest.raises(SystemExit) as exc:
        main(["export", str(runs["ppo"]), "--format", "tflite", "--out", str(tmp_path / "t.tflite")])
    assert exc.value.code == 2 and "invalid choice: 'tflite'" in capsys.readouterr().err
    with pytest.raises(UserError, match="--format: must be one of onnx, torchscript"):
        export_policy(runs["ppo"], "tflite", tmp_path / "t.tflite")
    # nothing was written anywhere: the existing export is untouched, no new or temporary files
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["early", "out"]
    assert sorted(p.name for p in early.iterdir()) == ["config.toml", "metrics.csv"]
    # --force replaces both files
    assert main(["export", str(runs["ppo"] / "checkpoints" / "latest.pt"), "--format", "onnx", "--out", str(model),
                 "--force", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["model_format"] == "onnx" and res["policy"]["file"].endswith("latest.pt")
    assert json.loads((out / "p.onnx.json").read_text())["model_format"] == "onnx"


def test_cli_export_exits_2_from_a_shell(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tprl_sumo.cli", "export", str(tmp_path), "--format", "onnx",
                           "--out", str(tmp_path / "m.onnx")], capture_output=True, text=True)
    assert proc.returncode == 2 and "holds neither policy.pt" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_bench_export_reports_every_runtime(runs):
    from tprl_sumo.bench.export import bench_export

    res = bench_export(runs["ddqn"], batch=7, calls=3, repeats=1)
    assert res["algo"] == "ddqn" and res["batch"] == 7 and set(res["export_s"]) == {"onnx", "torchscript"}
    for key in ("torch_act_us", "torch_batch_us", "torchscript_one_us", "torchscript_batch_us",
                "onnxruntime_one_us", "onnxruntime_batch_us"):
        assert res[key] > 0, key
