"""DirectCollector yields the batch TorchRL's Collector yields: same keys, shapes, dtypes and values, the same
sampled actions from the same torch RNG state, resets at the same steps (real SUMO, short episodes)."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector

from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.direct_collector import DirectCollector, make_collector
from tprl_sumo.agents.env_handle import build_env
from tprl_sumo.agents.policy import build_mlp
from tprl_sumo.agents.ppo import SampleCategorical


def _batches(kind: str, variant: str, frames: int, n_batches: int, reset_between: bool):
    cfg = TrainConfig().with_overrides({"env.scenario": "oval_train", "env.variant": variant,
                                        "env.max_episode_time": 12.0})
    envh = build_env(cfg)
    try:
        torch.manual_seed(3)
        net = build_mlp(envh.obs_size, 3, (64, 32), "tanh")
        actor = SampleCategorical(net)
        torch.manual_seed(11)  # the acting policy's samples come from here, also the one when it is built
        if kind == "torchrl":
            col = Collector(envh.env, actor, frames_per_batch=frames, total_frames=-1, track_traj_ids=False,
                            auto_register_policy_transforms=False)
        else:
            col = make_collector(envh, actor, frames, "direct")
            assert isinstance(col, DirectCollector)
        col.set_seed(7)
        col.reset()
        out, it = [], iter(col)
        for b in range(n_batches):
            if reset_between and b:
                col.set_seed(8 + b)
                col.reset()
            out.append(next(it).clone())
        col.shutdown()
        return out, envh.meter.env_s
    finally:
        envh.close()


def _assert_same(a, b) -> None:
    keys_a = sorted(a.keys(include_nested=True, leaves_only=True), key=str)
    keys_b = sorted(b.keys(include_nested=True, leaves_only=True), key=str)
    assert keys_a == keys_b
    for k in keys_a:
        x, y = a.get(k), b.get(k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert torch.equal(x, y), k


@pytest.mark.parametrize("variant,frames,n,reset_between", [
    ("no-skip", 700, 2, False),   # an episode ends every ~600 steps: resets inside and carry-over across batches
    ("tprl", 9, 3, True),         # N = 300: an episode of 12 s is 2 env steps; seeded resets between batches
])
def test_direct_collector_equals_torchrl_collector(variant, frames, n, reset_between):
    ref, _ = _batches("torchrl", variant, frames, n, reset_between)
    got, env_s = _batches("direct", variant, frames, n, reset_between)
    assert any(bool(b["next", "done"].any()) for b in ref), "the case must cross an episode end"
    for a, b in zip(ref, got, strict=True):
        _assert_same(a, b)
    assert env_s > 0.0  # the meter sees the env time of the direct path too


def test_make_collector_torchrl_when_asked():
    cfg = TrainConfig().with_overrides({"env.scenario": "oval_train", "env.max_episode_time": 12.0})
    envh = build_env(cfg)
    try:
        col = make_collector(envh, SampleCategorical(build_mlp(envh.obs_size, 3, (8,), "tanh")), 2, "torchrl")
        assert isinstance(col, Collector)
        col.shutdown()
    finally:
        envh.close()


def test_run_collector_is_validated():
    from tprl_sumo.errors import UserError

    with pytest.raises(UserError, match="run.collector"):
        TrainConfig().with_overrides({"run.collector": "fast"})


@pytest.mark.parametrize("activation", ["tanh", "relu", "elu"])
def test_mlp_inference_equals_the_module(activation):
    from tprl_sumo.agents.policy import mlp_inference

    torch.manual_seed(0)
    net = build_mlp(5, 3, (64, 32), activation)
    fast = mlp_inference(net)
    assert fast is not net
    with torch.no_grad():
        for shape in [(5,), (7, 5), (2, 3, 5)]:
            x = torch.randn(*shape)
            assert torch.equal(fast(x), net(x))
        net[0].weight.add_(0.5)  # follows the live parameters
        x = torch.randn(5)
        assert torch.equal(fast(x), net(x))
    other = torch.nn.Sequential(torch.nn.Linear(5, 3), torch.nn.Softplus())
    assert mlp_inference(other) is other  # a layer it does not know: the module itself
