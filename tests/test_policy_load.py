"""load_policy: round trip of the policy record, run-dir resolution, and clear errors for bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tprl_sumo.agents.policy import build_mlp, load_policy, policy_record
from tprl_sumo.errors import UserError


def _record(obs_size: int = 5, hidden=(64, 32), seed: int = 0, epoch: int = 3) -> tuple[dict, torch.nn.Module]:
    torch.manual_seed(seed)
    net = build_mlp(obs_size, 3, list(hidden), "tanh")
    rec = policy_record(net, algo="ppo", variant="tprl", scenario="oval_train", obs_size=obs_size,
                        rule_names=["R1", "R2"], hidden=list(hidden), activation="tanh", epoch=epoch,
                        config={"run": {"algo": "ppo"}, "env": {"observation": "paper"}})
    return rec, net


def test_round_trip_acts_as_the_saved_net(tmp_path):
    rec, net = _record()
    torch.save(rec, tmp_path / "policy.pt")
    pol = load_policy(tmp_path / "policy.pt")
    assert (pol.algo, pol.variant, pol.scenario, pol.obs_size, pol.rule_names, pol.epoch) == \
        ("ppo", "tprl", "oval_train", 5, ["R1", "R2"], 3)
    assert pol.config["run"]["algo"] == "ppo"
    obs = np.random.default_rng(1).normal(size=(200, 5)).astype(np.float32)
    expected = net(torch.from_numpy(obs)).argmax(-1).numpy()
    assert np.array_equal(pol.act_batch(obs), expected)
    assert [pol.act(o) for o in obs[:20]] == expected[:20].tolist()
    assert all(isinstance(pol.act(o), int) for o in obs[:3])
    assert len(set(expected.tolist())) > 1  # a random net does not map everything to one action


def test_run_dir_prefers_policy_pt_then_latest_checkpoint(tmp_path):
    final, _ = _record(seed=1, epoch=9)
    latest, _ = _record(seed=2, epoch=4)
    (tmp_path / "checkpoints").mkdir()
    torch.save({"format": "tprl-checkpoint", "version": 1, "policy": latest}, tmp_path / "checkpoints" / "latest.pt")
    assert load_policy(tmp_path).epoch == 4  # no policy.pt yet (run in progress): the latest checkpoint
    torch.save(final, tmp_path / "policy.pt")
    assert load_policy(tmp_path).epoch == 9
    assert load_policy(tmp_path / "checkpoints" / "latest.pt").epoch == 4


def test_missing_paths_name_the_path(tmp_path):
    with pytest.raises(UserError, match="no-such-run"):
        load_policy(tmp_path / "no-such-run")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=r"empty.*policy\.pt"):
        load_policy(tmp_path / "empty")


def test_corrupt_and_foreign_files(tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"\x00not a torch file" * 10)
    with pytest.raises(UserError, match=r"policy\.pt: not a readable"):
        load_policy(bad)
    rec, _ = _record()
    good = tmp_path / "good.pt"
    torch.save(rec, good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(UserError, match="truncated.pt"):
        load_policy(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(UserError, match="foreign.pt: not a tprl policy"):
        load_policy(foreign)
    old = dict(rec, version=99)
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(UserError, match="version 99"):
        load_policy(tmp_path / "old.pt")
    lacking = {k: v for k, v in rec.items() if k != "rule_names"}
    torch.save(lacking, tmp_path / "lacking.pt")
    with pytest.raises(UserError, match="lacks rule_names"):
        load_policy(tmp_path / "lacking.pt")


def test_incompatible_weights_and_obs_size(tmp_path):
    rec, _ = _record(obs_size=11)
    rec = dict(rec, obs_size=5)  # weights of an 11-input net claimed as 5
    torch.save(rec, tmp_path / "mismatch.pt")
    with pytest.raises(UserError, match="mismatch.pt: weights do not fit"):
        load_policy(tmp_path / "mismatch.pt")

    rec, _ = _record(obs_size=5)
    torch.save(rec, tmp_path / "p.pt")
    with pytest.raises(UserError, match="size 5, the env gives 11"):
        load_policy(tmp_path / "p.pt", expected_obs_size=11)
    pol = load_policy(tmp_path / "p.pt", expected_obs_size=5)
    with pytest.raises(UserError, match="expects observations of size 5"):
        pol.act(np.zeros(11, dtype=np.float32))
    with pytest.raises(UserError, match="one observation"):
        pol.act(np.zeros((2, 5), dtype=np.float32))


def test_sampled_actions_follow_the_policy_distribution(tmp_path):
    """PPO samples from softmax(logits); DDQN is epsilon-greedy at the run's eps_end; one seed, one sequence."""
    rec, net = _record()
    torch.save(rec, tmp_path / "policy.pt")
    pol = load_policy(tmp_path / "policy.pt")
    obs = np.random.default_rng(3).normal(size=5).astype(np.float32)
    probs = torch.softmax(net(torch.from_numpy(obs)), -1).detach().numpy()
    draws = [pol.sample(obs, np.random.default_rng(0)) for _ in range(3)]
    assert len(set(draws)) == 1  # same generator state, same action
    rng = np.random.default_rng(11)
    n = 20000
    freq = np.bincount([pol.sample(obs, rng) for _ in range(n)], minlength=3) / n
    assert np.allclose(freq, probs, atol=4 * np.sqrt(0.25 / n))  # within 4 sigma of every probability

    rec["algo"] = "ddqn"
    rec["config"] = {"run": {"algo": "ddqn"}, "ddqn": {"eps_end": 0.3}}
    torch.save(rec, tmp_path / "q.pt")
    q = load_policy(tmp_path / "q.pt")
    greedy = q.act(obs)
    rng = np.random.default_rng(12)
    freq = np.bincount([q.sample(obs, rng) for _ in range(n)], minlength=3) / n
    expected = np.full(3, 0.1)
    expected[greedy] += 0.7
    assert np.allclose(freq, expected, atol=4 * np.sqrt(0.25 / n))
