"""Training runs on the real oval (tiny budgets): run dir, determinism, resume, errors, variants, multi-agent,
DDQN, workers, Ctrl-C, and a learning check against the uniform-random policy (slow)."""

from __future__ import annotations

import argparse
import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents import load_policy, train
from tprl_sumo.agents.batch import episode_metrics, flat_samples
from tprl_sumo.agents.config import SECTIONS, TrainConfig, config_reference, field_docs, load_config
from tprl_sumo.agents.env_handle import EnvHandle
from tprl_sumo.agents.metrics_log import PLACEMENT_COLUMNS, TIME_COLUMNS
from tprl_sumo.cli import main
from tprl_sumo.cli.train import config_from_args, register
from tprl_sumo.data import SCENARIOS_DIR
from tprl_sumo.errors import UserError

REPO = Path(__file__).resolve().parent.parent
OVAL = str(SCENARIOS_DIR / "oval_train.toml")
TWO_EGOS = SCENARIOS_DIR / "oval_two_egos.toml"
TINY = ["--steps-per-epoch", "600", "--max-episode-time", "20", "--no-progress"]  # tprl: 2 env steps per epoch


def tiny_config(**over) -> TrainConfig:
    base = {"env.scenario": OVAL, "run.steps_per_epoch": 600, "run.epochs": 2, "env.max_episode_time": 20.0,
            "run.progress": False, "run.tensorboard": False}
    base.update(over)
    return TrainConfig().with_overrides(base)


def rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def no_time(rs: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in TIME_COLUMNS + PLACEMENT_COLUMNS} for r in rs]


def weights(path: Path) -> dict[str, torch.Tensor]:
    ck = torch.load(path, weights_only=True)
    return {f"{m}.{k}": v for m, sd in ck["modules"].items() if m in ("policy", "value", "q")
            for k, v in sd.items()}


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------------------------------ end to end
def test_cli_end_to_end_writes_the_run_dir(tmp_path):
    out = tmp_path / "run"
    rc = main(["train", "--scenario", OVAL, "--algo", "ppo", "--variant", "tprl", "--seed", "3", "--out", str(out),
               "--epochs", "2", *TINY])
    assert rc == 0
    for f in ("config.toml", "metrics.csv", "checkpoints/latest.pt", "checkpoints/best.pt", "policy.pt"):
        assert (out / f).is_file(), f
    cfg = load_config(out / "config.toml")
    assert (cfg.run.seed, cfg.run.algo, cfg.env.variant, cfg.run.epochs, cfg.run.steps_per_epoch) == \
        (3, "ppo", "tprl", 2, 600)
    assert cfg.ppo == TrainConfig().ppo  # the paper's defaults, resolved into the file
    rs = rows(out)
    assert [int(r["epoch"]) for r in rs] == [1, 2]
    assert {"ep_R1", "ep_R2", "ep_return", "refusals", "emergency_brakes", "loss_policy", "kl"} <= set(rs[0])
    # tprl: ceil(600 / 300) = 2 env steps = 2 samples per epoch, each up to N = 300 sim steps
    assert [int(r["env_steps"]) for r in rs] == [2, 4]
    assert all(int(r["samples"]) == 2 for r in rs)
    assert 0 < int(rs[0]["sim_steps"]) <= 600 and int(rs[1]["sim_steps"]) <= 1200
    assert int(rs[-1]["episodes_total"]) >= 1  # a 20 s episode (ego from 8 s on) fits in an epoch
    r1 = float(rs[0]["ep_R1"]) + float(rs[0]["ep_R2"])
    assert r1 <= 0.0 and float(rs[0]["ep_return"]) <= 0.0  # the paper preset only penalises
    assert int(rs[-1]["grad_steps"]) == 160
    pol = load_policy(out)
    assert (pol.algo, pol.variant, pol.scenario, pol.obs_size, pol.rule_names, pol.epoch) == \
        ("ppo", "tprl", "oval_train", 5, ["R1", "R2"], 2)
    assert pol.act(np.zeros(5, dtype=np.float32)) in (0, 1, 2)
    latest = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)
    assert latest["epoch"] == 2 and latest["config"] == cfg.to_dict()


def test_tensorboard_events_only_when_installed(tmp_path):
    import importlib.util

    train(tiny_config(**{"run.tensorboard": True, "run.epochs": 1}), tmp_path / "r")
    events = list((tmp_path / "r" / "tb").glob("events.out.tfevents.*"))
    if importlib.util.find_spec("tensorboard") is None:
        assert not (tmp_path / "r" / "tb").exists()  # optional dependency: silently skipped
        return
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert len(events) == 1
    acc = EventAccumulator(str(tmp_path / "r" / "tb"))
    acc.Reload()
    assert {"charts/ep_return", "charts/ep_R1", "losses/kl", "time/time_epoch_s"} <= set(acc.Tags()["scalars"])
    (row,) = rows(tmp_path / "r")
    (ev,) = acc.Scalars("charts/reward_per_ksim")
    assert ev.step == int(row["sim_steps"]) and ev.value == pytest.approx(float(row["reward_per_ksim"]))


def test_same_seed_same_run_other_seed_other_run(tmp_path):
    train(tiny_config(), tmp_path / "a")
    train(tiny_config(), tmp_path / "b")
    train(tiny_config(**{"run.seed": 1}), tmp_path / "c")
    a, b, c = (no_time(rows(tmp_path / x)) for x in "abc")
    assert a == b
    assert a != c
    assert same_weights(weights(tmp_path / "a/checkpoints/latest.pt"), weights(tmp_path / "b/checkpoints/latest.pt"))


@pytest.mark.parametrize("algo", ["ppo", "ddqn"])
def test_resume_equals_an_uninterrupted_run(tmp_path, algo):
    over = {"run.algo": algo, "run.epochs": 3, "ddqn.learning_starts": 1, "ddqn.collect_sim_steps": 300}
    train(tiny_config(**over), tmp_path / "full")
    train(tiny_config(**{**over, "run.epochs": 1}), tmp_path / "part")
    train(tiny_config(**over), tmp_path / "part", resume=True)
    full, part = rows(tmp_path / "full"), rows(tmp_path / "part")
    assert len(full) == 3 and no_time(part) == no_time(full)
    assert int(full[-1]["grad_steps"]) > 0
    assert same_weights(weights(tmp_path / "full/checkpoints/latest.pt"),
                        weights(tmp_path / "part/checkpoints/latest.pt"))
    a, b = load_policy(tmp_path / "full"), load_policy(tmp_path / "part")
    obs = np.random.default_rng(0).normal(size=(64, 5)).astype(np.float32)
    assert np.array_equal(a.logits(obs), b.logits(obs))


def test_resume_after_a_kill_drops_rows_beyond_the_checkpoint(tmp_path):
    train(tiny_config(), tmp_path / "full")
    part = tmp_path / "part"
    train(tiny_config(**{"run.epochs": 1}), part)
    # as if killed after epoch 2's metrics row was written but before its checkpoint, mid-way through a row
    with open(part / "metrics.csv", "a") as f:
        f.write(",".join(["2"] + ["999"] * (len(rows(part)[0]) - 1)) + "\n3,12")
    train(tiny_config(), part, resume=True)
    assert no_time(rows(part)) == no_time(rows(tmp_path / "full"))


# --------------------------------------------------------------------------------------------- refusals
def test_occupied_run_dir_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--scenario", OVAL, "--out", str(out), "--epochs", "1", *TINY]) == 0
    capsys.readouterr()
    assert main(["train", "--scenario", OVAL, "--out", str(out), "--epochs", "1", *TINY]) == 2
    err = capsys.readouterr().err
    assert "holds a training run" in err and "--resume" in err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(["train", "--scenario", OVAL, "--out", str(other), *TINY]) == 2
    assert "is not empty" in capsys.readouterr().err
    # --resume with another config is refused and names the key; with a raised epoch count it continues
    assert main(["train", "--out", str(out), "--resume", "--algo", "ddqn"]) == 2
    err = capsys.readouterr().err
    assert "run.algo" in err and "'ppo'" in err and "'ddqn'" in err
    assert main(["train", "--out", str(out), "--resume", "--set", "ppo.clip=0.3"]) == 2
    assert "ppo.clip" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "nothing"), "--resume"]) == 2
    assert "no config.toml" in capsys.readouterr().err
    assert main(["train", "--out", str(out), "--resume", "--epochs", "2"]) == 0
    assert [r["epoch"] for r in rows(out)] == ["1", "2"]
    assert load_config(out / "config.toml").run.epochs == 2


@pytest.mark.parametrize("argv, key", [
    (["--set", "ppo.clipp=0.1"], "ppo.clipp"),
    (["--set", "ppo.clip=2"], "ppo.clip"),
    (["--set", "ppo.hidden=[64, 0]"], "ppo.hidden"),
    (["--set", "ppo.minibatch=\"many\""], "ppo.minibatch"),
    (["--set", "nosuch.key=1"], "[nosuch]"),
    (["--set", "justakey"], "SECTION.KEY=VALUE"),
    (["--workers", "0"], "env.workers"),
    (["--epochs", "0"], "run.epochs"),
    (["--steps-per-epoch", "-5"], "run.steps_per_epoch"),
    (["--max-episode-time", "-1"], "env.max_episode_time"),
    (["--set", "env.period_gamma=1.5"], "env.period_gamma"),
    (["--set", "ddqn.target_update=\"sometimes\""], "ddqn.target_update"),
    (["--scenario", "no/such/scenario.toml"], "env.scenario"),
])
def test_bad_arguments_exit_2_naming_the_key(tmp_path, capsys, argv, key):
    assert main(["train", "--out", str(tmp_path / "run"), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert key in err, err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_bad_config_files_exit_2(tmp_path, capsys):
    cases = {
        "unknown_key.toml": ("[ppo]\npolicy_lrr = 0.1\n", "ppo.policy_lrr"),
        "wrong_type.toml": ("[ddqn]\nbuffer_size = \"big\"\n", "ddqn.buffer_size"),
        "bad_choice.toml": ("[env]\nvariant = \"sometimes\"\n", "env.variant"),
        "not_toml.toml": ("[ppo\nclip = 0.1\n", "not valid TOML"),
        "bad_bool.toml": ("[run]\nprogress = 1\n", "run.progress"),
    }
    for name, (text, key) in cases.items():
        (tmp_path / name).write_text(text)
        assert main(["train", "--out", str(tmp_path / "run"), "--config", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert key in err and name in err, (name, err)
    assert main(["train", "--out", str(tmp_path / "run"), "--config", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml: config file not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse's own choices: exit 2 too
        main(["train", "--out", str(tmp_path / "run"), "--variant", "bogus"])
    assert exc.value.code == 2


def test_built_in_presets(tmp_path, capsys, monkeypatch):
    """`--config paper` is the paper's table (= the defaults but for its 100 epochs); `--config tuned` loads and
    validates; an unknown name lists the presets (exit 2)."""
    from tprl_sumo.agents.config import builtin_configs

    assert builtin_configs() == ["paper", "tuned"]
    paper = load_config("paper")
    assert paper == TrainConfig().with_overrides({"run.epochs": 100})
    assert (paper.ppo.policy_lr, paper.ppo.value_lr, paper.ppo.train_iters, paper.ppo.minibatch, paper.ppo.clip,
            paper.ppo.gamma, paper.ppo.gae_lambda, paper.ppo.hidden, paper.ppo.activation) == \
        (1e-3, 3e-4, 80, 46, 0.2, 0.99, 0.97, [64, 32], "tanh")  # the paper's table
    tuned = load_config("tuned")
    assert (tuned.run.algo, tuned.env.variant, tuned.env.randomize) == ("ddqn", "tprl", True)
    assert scenario_mod.load(tuned.env.scenario).reward.preset == "progress"
    assert main(["train", "--out", str(tmp_path / "r"), "--config", "tuned", "--seed", "3", "--print-config"]) == 0
    assert 'algo = "ddqn"' in capsys.readouterr().out
    (tmp_path / "tuned").mkdir()  # a directory of that name in the working directory does not hide the preset
    monkeypatch.chdir(tmp_path)
    assert load_config("tuned") == tuned
    assert main(["train", "--out", str(tmp_path / "r"), "--config", "tunde"]) == 2
    assert "no built-in preset of that name (built-in: paper, tuned)" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_config_precedence_and_round_trip(tmp_path):
    (tmp_path / "c.toml").write_text("[ppo]\nclip = 0.1\nhidden = [32, 16]\n[run]\nseed = 5\nepochs = 9\n")
    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    args = p.parse_args(["train", "--out", str(tmp_path / "r"), "--config", str(tmp_path / "c.toml"),
                         "--epochs", "4", "--set", "ppo.gae_lambda=0.9"])
    cfg = config_from_args(args)
    assert (cfg.ppo.clip, cfg.ppo.hidden, cfg.run.seed, cfg.run.epochs, cfg.ppo.gae_lambda) == \
        (0.1, [32, 16], 5, 4, 0.9)  # file over defaults, flags and --set over the file
    assert Path(cfg.env.scenario).is_absolute() and Path(cfg.env.scenario).is_file()
    (tmp_path / "resolved.toml").write_text(cfg.to_toml())
    assert load_config(tmp_path / "resolved.toml") == cfg
    with pytest.raises(UserError, match="ppo.clip"):
        cfg.with_overrides({"ppo.clip": 0.0})


def test_docs_list_every_config_field():
    text = (REPO / "docs" / "training.md").read_text()
    assert config_reference() in text, "docs/training.md is out of date: paste config_reference() into it"
    for name, cls in SECTIONS.items():
        docs = field_docs(cls)
        assert set(docs) == {f for f in cls.__dataclass_fields__}, f"[{name}] field without a docstring"


def test_egos_in_two_groups_are_refused_before_the_run_dir(tmp_path, capsys):
    text = TWO_EGOS.read_text().replace('"ego_0"', '"car_0"').replace('"ego_1"', '"bus_1"')
    (tmp_path / "groups.toml").write_text(text.replace('name = "oval_two_egos"', 'name = "groups"'))
    out = tmp_path / "run"
    assert main(["train", "--scenario", str(tmp_path / "groups.toml"), "--out", str(out), *TINY]) == 2
    assert "form the groups ['bus', 'car']" in capsys.readouterr().err
    assert not out.exists()


def test_a_ray_address_with_no_cluster_is_refused_before_anything_is_written(tmp_path, capsys):
    """A closed local port as --ray: train, reproduce and sweep exit 2 naming --ray after one refused TCP
    connection (ray.init would retry there for minutes), their directories as they were."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        addr = f"127.0.0.1:{s.getsockname()[1]}"  # closed once the block ends: nothing listens there
    empty = tmp_path / "rep"
    empty.mkdir()
    for argv, out in ((["train", "--collectors", "2", "--out", str(tmp_path / "run"), *TINY], tmp_path / "run"),
                      (["reproduce", "--budget", "tiny", "--out", str(tmp_path / "new")], tmp_path / "new"),
                      (["reproduce", "--budget", "tiny", "--out", str(empty)], empty),
                      (["sweep", "--study", str(tmp_path / "study"), "--trials", "1"], tmp_path / "study")):
        assert main([*argv, "--ray", addr]) == 2, argv
        assert f"--ray: no Ray cluster at {addr} (a TCP connection to {addr} failed" in capsys.readouterr().err
        assert (list(out.iterdir()) == [] if out == empty else not out.exists()), argv


def test_a_failed_start_leaves_no_run_dir_and_no_open_simulation(tmp_path, monkeypatch):
    import tprl_sumo.agents.ppo as ppo

    class Broken:
        def __init__(self, *a, **k):
            raise RuntimeError("collector exploded")

    with monkeypatch.context() as m:
        m.setattr(ppo, "build_collector", Broken)
        with pytest.raises(RuntimeError, match="exploded"):
            train(tiny_config(), tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing half-made to refuse or resume
    train(tiny_config(**{"run.epochs": 1}), tmp_path / "run")  # the env of the failed start was closed
    assert len(rows(tmp_path / "run")) == 1


# ------------------------------------------------------------------------------------ sample accounting
def test_frames_per_epoch():
    def handle(sim_per_step: int, workers: int = 1) -> EnvHandle:
        return EnvHandle(env=None, meter=None, group=None, n_agents=1, workers=workers, obs_size=5,  # type: ignore
                         rule_names=[], scenario_name="x", sim_per_env_step=sim_per_step)

    assert handle(300).frames_per_epoch(20000) == 67  # tprl: ceil(20000 / 300) samples
    assert handle(1).frames_per_epoch(20000) == 20000  # no-skip / period-skip: one sample per sim step
    assert handle(300, workers=2).frames_per_epoch(20000) == 68  # whole collector steps of 2 envs
    assert handle(300, workers=2).frames_per_epoch(10) == 2


@pytest.mark.parametrize("variant, env_steps", [("no-skip", 600), ("period-skip", 600), ("tprl", 2),
                                                ("tprl-mean", 2)])
def test_variants_sample_accounting(tmp_path, variant, env_steps):
    train(tiny_config(**{"env.variant": variant, "run.epochs": 1, "env.max_episode_time": 60.0}), tmp_path / "r")
    (r,) = rows(tmp_path / "r")
    assert int(r["env_steps"]) == env_steps and int(r["samples"]) == env_steps
    assert int(r["sim_steps"]) == 600  # the same simulated time for every variant (no episode end in 60 s)
    assert int(r["episodes"]) == 0 and r["ep_return"] == ""
    assert math.isfinite(float(r["reward_per_ksim"])) and float(r["reward_per_ksim"]) <= 0.0


# --------------------------------------------------------------------------------------- batch helpers
def _ma_handle() -> EnvHandle:
    return EnvHandle(env=None, meter=None, group="ego", n_agents=2, workers=1, obs_size=5,  # type: ignore
                     rule_names=["R1", "R2"], scenario_name="x", sim_per_env_step=300)


def _ma_batch() -> TensorDict:
    """T = 4 steps, 2 agents: agent 1 inactive for the first two steps; episode ends at t = 2."""
    T, A = 4, 2
    active = torch.tensor([[1, 0], [1, 0], [1, 1], [1, 1]], dtype=torch.float32)
    reward = torch.tensor([[-1.0, 0.0], [-2.0, 0.0], [-3.0, -10.0], [-4.0, -20.0]])
    rules = torch.stack([reward, torch.zeros(T, A)], -1)
    done = torch.tensor([False, False, True, False])
    sim = torch.full((T, A), 300.0) * active
    info = lambda: {"active": active, "rule_reward": rules, "sim_steps": sim, "progress": 0.5 * active,  # noqa: E731
                    "refused": torch.tensor([[1.0, 0], [0, 0], [0, 1], [0, 0]]), "emergency_brakes": torch.zeros(T, A)}
    ego = TensorDict({"observation": torch.arange(T * A * 5, dtype=torch.float32).reshape(T, A, 5),
                      "action": torch.arange(T * A).reshape(T, A) % 3, "mask": torch.ones(T, A, dtype=torch.bool),
                      "info": info()}, batch_size=[T, A])
    nxt_ego = TensorDict({"reward": reward[..., None], "done": done[:, None, None].expand(T, A, 1).clone(),
                          "terminated": torch.zeros(T, A, 1, dtype=torch.bool),
                          "observation": torch.zeros(T, A, 5), "info": info()}, batch_size=[T, A])
    return TensorDict({"ego": ego, "next": TensorDict({"ego": nxt_ego, "done": done[:, None]}, [T])}, batch_size=[T])


def test_multiagent_samples_only_active_agents():
    data = _ma_batch()
    s = flat_samples(data, _ma_handle(), ["observation", "action"], next_keys=("reward", "done"))
    assert s.numel() == 6  # 4 steps of agent 0 + 2 active steps of agent 1
    assert s["next", "reward"].reshape(-1).tolist() == [-1.0, -2.0, -3.0, -10.0, -4.0, -20.0]
    assert s["observation"][:, 0].tolist() == [0.0, 10.0, 20.0, 25.0, 30.0, 35.0]


def test_episode_metrics_of_a_known_batch():
    m = episode_metrics(_ma_batch(), _ma_handle())
    assert m["episodes"] == 1  # one finished episode (t = 0..2), t = 3 is cut by the epoch end
    assert m["ep_return"] == pytest.approx(((-1 - 2 - 3) + (-10)) / 2)  # mean over the two agents
    assert m["ep_R1"] == pytest.approx(-8.0) and m["ep_R2"] == 0.0
    assert m["ep_len_sim"] == 900.0 and m["epoch_sim_steps"] == 1200
    assert m["samples"] == 6 and m["refusals"] == 2
    assert m["reward_per_ksim"] == pytest.approx((-10 - 30) / 2 / 1200 * 1000)
    # the env's per-step reward: rules + progress (6 active agent-steps x 0.5), not the learner's reward
    assert m["step_reward_per_ksim"] == pytest.approx((-10 - 30 + 3.0) / 2 / 1200 * 1000)
    assert m["ksim_R1"] == pytest.approx(-40 / 2 / 1200 * 1000) and m["ksim_R2"] == 0.0


def test_acting_policy_matches_the_loss_actor():
    """The collector's SampleCategorical samples from, and logs the log-prob of, the loss's ProbabilisticActor."""
    from torchrl.data import Categorical

    from tprl_sumo.agents.policy import build_mlp
    from tprl_sumo.agents.ppo import SampleCategorical, make_actor

    torch.manual_seed(0)
    net = build_mlp(5, 3, [64, 32], "tanh")
    with torch.no_grad():
        net[-1].bias.copy_(torch.tensor([1.0, 0.0, -1.0]))  # distinct action probabilities
    obs = torch.randn(4, 5).repeat(5000, 1)  # 4 observations x 5000 draws
    td = SampleCategorical(net, "ego")(TensorDict({"ego": {"observation": obs}}, batch_size=[]))
    loss_actor = make_actor(net, Categorical(n=3, shape=(), dtype=torch.int64))
    with torch.no_grad():
        dist = loss_actor.get_dist(TensorDict({"observation": obs}, batch_size=[obs.shape[0]]))
    assert torch.allclose(td["ego", "action_log_prob"], dist.log_prob(td["ego", "action"]), atol=1e-6)
    probs = dist.probs[:4]
    freq = torch.stack([torch.bincount(td["ego", "action"][i::4], minlength=3) / 5000.0 for i in range(4)])
    assert torch.allclose(freq, probs, atol=0.03)  # 5000 draws: sd of a frequency <= 0.007


# ------------------------------------------------------------------------------------------ other paths
def test_ddqn_runs_and_produces_a_loadable_policy(tmp_path):
    cfg = tiny_config(**{"run.algo": "ddqn", "run.epochs": 3, "ddqn.learning_starts": 2,
                         "ddqn.collect_sim_steps": 300, "ddqn.eps_anneal_sim_steps": 1800})
    summary = train(cfg, tmp_path / "r")
    rs = rows(tmp_path / "r")
    assert len(rs) == 3 and summary["epochs"] == 3
    assert int(rs[-1]["grad_steps"]) > 0 and math.isfinite(float(rs[-1]["loss_td"]))
    eps = [float(r["epsilon"]) for r in rs]
    # linear from 1 to 0.05 over 1800 sim steps = 6 env steps, stepped after each chunk (2 env steps an epoch)
    assert eps == pytest.approx([1 - 0.95 * k / 3 for k in (1, 2, 3)], abs=1e-6)
    assert rs[0]["loss_policy"] == ""  # PPO columns stay empty
    pol = load_policy(tmp_path / "r" / "policy.pt")
    assert pol.algo == "ddqn" and pol.obs_size == 5
    assert pol.act(np.zeros(5, dtype=np.float32)) in (0, 1, 2)
    ck = torch.load(tmp_path / "r/checkpoints/latest.pt", weights_only=True)
    assert ck["modules"]["buffer"] is not None  # the replay buffer is part of the resumable state


def _active_samples(sc, n_steps: int) -> int:
    """Expected agent-steps with an active agent: the env resets when the first ego departs (one sim step
    after), then every env step spans N sim steps; an ego is active once its departure time has passed."""
    dt, n = sc.step_length, sc.decision_period
    t0 = min(v.depart_time for v in sc.egos) + dt
    return sum(1 for k in range(n_steps) for v in sc.egos if t0 + k * n * dt > v.depart_time)


def test_multiagent_ppo_on_two_egos(tmp_path):
    sc = scenario_mod.load(TWO_EGOS)
    assert [v.id for v in sc.egos] == ["ego_0", "ego_1"]
    cfg = tiny_config(**{"env.scenario": str(TWO_EGOS), "run.steps_per_epoch": 1200, "env.max_episode_time": 40.0})
    train(cfg, tmp_path / "r")
    rs = rows(tmp_path / "r")
    assert [int(r["env_steps"]) for r in rs] == [4, 8]
    expected = _active_samples(sc, 4)
    assert expected == 6  # ego_1 departs 8 s after ego_0: inactive for the first two periods
    assert all(int(r["samples"]) == expected for r in rs)
    assert int(rs[-1]["grad_steps"]) == 160
    pol = load_policy(tmp_path / "r")
    assert pol.scenario == "oval_two_egos" and pol.obs_size == 5


def test_bench_train_reports_the_breakdown():
    from tprl_sumo.bench.train import bench_train, format_bench

    res = bench_train(scenario=OVAL, steps_per_epoch=900, epochs=1, env_split_steps=2)
    assert res["env_steps_per_epoch"] == 3 and 0 < res["sim_steps_per_epoch"] <= 900
    assert res["collect_sim_steps_per_s"] > 0 and res["update_s_per_epoch"] > 0
    b = res["breakdown"]
    parts = b["env_s"] + b["policy_s"] + b["collector_overhead_s"] + b["update_s"] + b["other_s"]
    assert parts == pytest.approx(res["epoch_s"], rel=0.05)
    assert b["env_s"] > b["policy_s"]
    assert res["env_split"]["env_steps"] == 2 and res["env_split"]["world_ms"] > 0
    assert "sim steps/s" in format_bench(res)


# ------------------------------------------------------------------------------------------------- slow
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "tprl_sumo.cli", "train", *args]


@pytest.mark.slow
def test_two_workers(tmp_path):
    # 1800 sim steps = 6 env steps = 3 per worker; an episode (ego from 8.02 s to 26 s) is 3 periods long
    cfg = tiny_config(**{"env.workers": 2, "run.steps_per_epoch": 1800, "env.max_episode_time": 26.0})
    train(cfg, tmp_path / "a")
    train(cfg, tmp_path / "b")
    a = rows(tmp_path / "a")
    assert [int(r["env_steps"]) for r in a] == [6, 12]
    assert all(int(r["episodes"]) == 2 for r in a)  # one per worker
    assert no_time(a) == no_time(rows(tmp_path / "b"))
    w1 = tiny_config(**{"run.steps_per_epoch": 1800, "env.max_episode_time": 26.0})
    train(w1, tmp_path / "one")
    one = rows(tmp_path / "one")
    assert [int(r["env_steps"]) for r in one] == [6, 12] and all(int(r["episodes"]) == 2 for r in one)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_leaves_a_resumable_run(tmp_path, workers):
    args = ["--scenario", OVAL, "--epochs", "4", "--steps-per-epoch", "1800", "--max-episode-time", "30",
            "--workers", str(workers), "--no-progress"]
    full = tmp_path / "full"
    assert main(["train", "--out", str(full), *args]) == 0  # the uninterrupted reference, in this process
    out = tmp_path / "run"
    # like Ctrl-C in a terminal: SIGINT to the whole process group (trainer and env workers)
    # (a shell's background job ignores SIGINT and its children inherit that, so a suite started with `&` would
    # see a trainer that Ctrl-C cannot stop: give it the default disposition, as in a terminal)
    proc = subprocess.Popen(_cli("--out", str(out), *args), cwd=REPO, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while not ((out / "metrics.csv").exists() and len(rows(out)) >= 1):
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    rc = proc.wait(timeout=60)
    err = proc.stderr.read()
    assert rc == 130, err
    assert "--resume" in err
    ck = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)
    assert 1 <= ck["epoch"] < 4 and not (out / "policy.pt").exists()
    res = subprocess.run(_cli("--out", str(out), "--resume"), cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert no_time(rows(out)) == no_time(rows(full))
    assert same_weights(weights(out / "checkpoints/latest.pt"), weights(full / "checkpoints/latest.pt"))


@pytest.mark.slow
def test_sigkill_loses_at_most_the_epoch_in_progress(tmp_path):
    out = tmp_path / "run"
    args = ["--scenario", OVAL, "--epochs", "3", "--steps-per-epoch", "1800", "--max-episode-time", "30",
            "--no-progress"]
    proc = subprocess.Popen(_cli("--out", str(out), *args), cwd=REPO, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not ((out / "metrics.csv").exists() and len(rows(out)) >= 1):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    time.sleep(0.7)  # somewhere inside epoch 2 (or its checkpoint write)
    proc.kill()
    proc.wait(timeout=30)
    ck = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)  # never torn
    assert ck["epoch"] >= 1
    assert subprocess.run(_cli("--out", str(out), "--resume"), cwd=REPO, capture_output=True).returncode == 0
    full = tmp_path / "full"
    assert main(["train", "--out", str(full), *args]) == 0
    assert no_time(rows(out)) == no_time(rows(full))


def _episode_return(env, act, seed: int) -> float:
    obs, _ = env.reset(seed=seed)
    total = 0.0
    while env.agents:
        obs, rew, *_ = env.step({"ego": act(obs["ego"])})
        total += rew["ego"]
    return total


@pytest.mark.slow
def test_ppo_beats_the_uniform_random_policy(tmp_path):
    """Paper reward preset, tprl, 112 s episodes: staying in the right lane scores 0 (the optimum), each
    period spent in the left lane up to about -95 (R1 every sim step, discounted over the period). Uniform random
    actions changes lanes often and scores about -570..-770 per episode. 8 paper-default epochs (~90k sim steps)
    must remove at least 75 % of the random policy's penalty on held-out seeds, with the greedy policy."""
    from tprl_sumo.envs import make_parallel_env

    cfg = TrainConfig().with_overrides({"env.scenario": OVAL, "env.max_episode_time": 120.0, "run.epochs": 8,
                                        "run.steps_per_epoch": 11400, "run.progress": False, "run.seed": 0})
    train(cfg, tmp_path / "r")
    rs = rows(tmp_path / "r")
    pol = load_policy(tmp_path / "r")
    env = make_parallel_env(OVAL, variant="tprl", max_time=120.0)
    try:
        seeds = [9001, 9002, 9003]
        rng = np.random.default_rng(0)
        random_ret = float(np.mean([_episode_return(env, lambda o: int(rng.integers(3)), s) for s in seeds]))
        learned_ret = float(np.mean([_episode_return(env, pol.act, s) for s in seeds]))
    finally:
        env.close()
    print(f"PPO greedy {learned_ret:.1f} vs uniform random {random_ret:.1f}; training returns "
          f"{[round(float(r['ep_return']), 1) for r in rs]}")
    assert random_ret < -200.0  # the comparison means something: random really leaves the right lane
    assert learned_ret > random_ret + 0.75 * abs(random_ret)
    assert float(rs[-1]["ep_return"]) > 0.5 * float(rs[0]["ep_return"])  # the training return improved too


@pytest.mark.slow
def test_record_every_k_epochs_writes_replayable_episodes(tmp_path):
    """run.record_every = 2: greedy episodes of epochs 2 and 4 under RUN_DIR/episodes/, exportable as replays."""
    from tprl_sumo.cli import main

    run = tmp_path / "run"
    assert main(["train", "--algo", "ppo", "--variant", "tprl", "--seed", "0", "--epochs", "4",
                 "--steps-per-epoch", "600", "--max-episode-time", "30", "--set", "run.record_every=2",
                 "--out", str(run), "--no-progress"]) == 0
    eps = run / "episodes"
    assert sorted(p.name for p in eps.iterdir() if p.is_dir()) == ["epoch_2", "epoch_4"]
    for k in (2, 4):
        assert (eps / f"epoch_{k}" / "recording" / "steps.csv").is_file()
        assert (eps / f"epoch_{k}" / "trace.csv").is_file()
    bundle = tmp_path / "bundle"
    assert main(["replay", "export", str(run), "--episode", "2", "--out", str(bundle)]) == 0
    assert (bundle / "replay.sumocfg").is_file()
