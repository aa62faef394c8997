"""PettingZoo / TorchRL environments on real SUMO: API tests, specs, the four time-period variants, masking."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test
from torchrl.envs import check_env_specs

from tprl_sumo.envs import make_parallel_env
from tprl_sumo.envs.torchrl_env import TPRLSingleAgentEnv, make_multiagent_env
from tprl_sumo.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
OVAL = ROOT / "scenarios" / "oval_train.toml"
TWO = ROOT / "scenarios" / "oval_two_egos.toml"
SMALL = dict(decision_period=25, max_time=40.0)  # short periods and episodes keep the API tests fast


def test_parallel_api_test() -> None:
    env = make_parallel_env(OVAL, variant="tprl", **SMALL)
    try:
        parallel_api_test(env, num_cycles=200)
    finally:
        env.close()


def test_parallel_seed_test() -> None:
    # the seed test interleaves two envs in one process: libsumo allows one simulation per process, so traci
    parallel_seed_test(lambda: make_parallel_env(OVAL, variant="no-skip", max_time=20.0, sumo_backend="traci"),
                       num_cycles=60)


def test_parallel_api_test_two_egos() -> None:
    env = make_parallel_env(TWO, variant="tprl", **SMALL)
    try:
        parallel_api_test(env, num_cycles=100)
    finally:
        env.close()


def test_late_ego_present_but_inactive_until_it_departs() -> None:
    env = make_parallel_env(TWO, variant="tprl", **SMALL)
    try:
        obs, infos = env.reset(seed=0)
        assert env.agents == ["ego_0", "ego_1"]
        assert infos["ego_0"]["active"] and not infos["ego_1"]["active"]
        assert not obs["ego_1"].any()
        seen_active = False
        for _ in range(30):
            obs, rew, term, trunc, infos = env.step({"ego_0": 0, "ego_1": 1})
            if not infos["ego_1"]["active"]:
                assert rew["ego_1"] == 0.0 and infos["ego_1"]["command"] == 0
            else:
                seen_active = True
                assert obs["ego_1"].any()
                break
        assert seen_active, "ego_1 departs at 16 s and becomes active"
    finally:
        env.close()


def _run_variant(variant: str, actions: list[int]) -> tuple[list[float], list[int], dict[str, list[float]], list[str]]:
    env = make_parallel_env(OVAL, variant=variant, decision_period=50, max_time=60.0, record_step_rewards=True)
    try:
        env.reset(seed=3)
        rewards, sim_steps, reasons = [], [], []
        per_env_step: list[list[float]] = []
        for act in actions:
            if not env.agents:
                break
            before = len(env.step_rewards["ego"])
            _, rew, _, _, infos = env.step({"ego": act})
            rewards.append(rew["ego"])
            sim_steps.append(infos["ego"]["sim_steps"])
            reasons.append(env.last_reason["ego"])
            per_env_step.append(env.step_rewards["ego"][before:])
        return rewards, sim_steps, {"per_env_step": per_env_step}, reasons
    finally:
        env.close()


def test_tprl_reward_is_discounted_sum_of_the_period() -> None:
    # change left at once, then stay: the ego ends up alone in the left lane and violates R1 step after step
    rewards, sim_steps, rec, _ = _run_variant("tprl", [1] + [0] * 12)
    assert sim_steps[:-1] == [50] * (len(sim_steps) - 1)
    assert any(r < 0 for r in rewards), "the scripted actions must produce rule violations"
    for r, per in zip(rewards, rec["per_env_step"]):
        expected = sum(0.99**n * x for n, x in enumerate(per))
        assert r == pytest.approx(expected, abs=1e-9)


def test_tprl_mean_reward_is_mean_of_the_period() -> None:
    rewards, sim_steps, rec, _ = _run_variant("tprl-mean", [1] + [0] * 12)
    assert any(r < 0 for r in rewards)
    for r, per in zip(rewards, rec["per_env_step"]):
        assert r == pytest.approx(float(np.mean(per)), abs=1e-9)
        assert -2.0 <= r <= 0.0


def test_no_skip_acts_every_step_and_is_refused_while_executing() -> None:
    rewards, sim_steps, rec, reasons = _run_variant("no-skip", [1] * 40)
    assert set(sim_steps) == {1}
    assert reasons[0] == "accepted"
    assert set(reasons[1:]) == {"trajectory executing"}
    for r, per in zip(rewards, rec["per_env_step"]):
        assert per == [r]


def test_period_skip_sends_only_every_n_steps_but_keeps_every_sample() -> None:
    rewards, sim_steps, rec, reasons = _run_variant("period-skip", [2] * 120)
    assert set(sim_steps) == {1} and len(rewards) == 120
    sent = [i for i, why in enumerate(reasons) if why != "not sent"]
    assert sent == [0, 50, 100]  # the env step at sim step k*N sends; the others are ignored
    assert reasons[0] == "no lane on that side"


def test_single_agent_specs_and_rollout() -> None:
    env = TPRLSingleAgentEnv(OVAL, variant="tprl", **SMALL)
    try:
        env.set_seed(0)
        check_env_specs(env)
        td = env.rollout(4)
        assert td["observation"].shape == (4, 5)
        assert td["next", "rule_reward"].shape == (4, 2)
        assert (td["next", "sim_steps"] == 25).all()
    finally:
        env.close()


def test_multiagent_wrapper_specs() -> None:
    env = make_multiagent_env(TWO, variant="tprl", **SMALL)
    try:
        assert env.group_map == {"ego": ["ego_0", "ego_1"]}
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", "ego", "reward"].shape == (3, 2, 1)
        assert td["next", "ego", "info", "active"].shape == (3, 2)
    finally:
        env.close()


def test_same_seed_same_episode() -> None:
    def run() -> list[np.ndarray]:
        env = make_parallel_env(OVAL, variant="tprl", **SMALL)
        out = []
        try:
            obs, _ = env.reset(seed=5)
            out.append(obs["ego"])
            for a in [1, 0, 2, 0, 0]:
                if not env.agents:
                    break
                obs, rew, *_ = env.step({"ego": a})
                out.append(np.append(obs["ego"], rew["ego"]))
        finally:
            env.close()
        return out

    a, b = run(), run()
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_bad_overrides_and_single_agent_with_two_egos() -> None:
    with pytest.raises(UserError, match="unknown overrides"):
        make_parallel_env(OVAL, varaint="tprl")
    with pytest.raises(UserError, match="variant: must be one of"):
        make_parallel_env(OVAL, variant="skip")
    with pytest.raises(UserError, match="needs exactly one"):
        TPRLSingleAgentEnv(TWO)


def test_randomize_draws_each_episode_from_the_scenario_table() -> None:
    """env.randomize: every reset draws a scenario from its [randomize] table, as a function of the reset seed."""
    def episode(env, seed: int):
        env.reset(seed=seed)
        sc = env._world.scenario
        return tuple((v.id, v.depart_time, v.desired_speed) for v in sc.vehicles)

    env = make_parallel_env("oval_train_tuned", variant="tprl", randomize=True, decision_period=25, max_time=20.0)
    try:
        drawn = [episode(env, s) for s in range(1, 7)]
        again = episode(env, 1)
    finally:
        env.close()
    assert again == drawn[0] and len(set(drawn)) == len(drawn)  # a function of the reset seed, new each seed
    assert len({len(d) for d in drawn}) > 1  # the number of targets is drawn too (1-3, plus the ego)
    base = {v.id: v for v in env.scenario.vehicles}
    lo, hi = env.scenario.randomize.speed_factor
    for vid, depart, speed in (x for d in drawn for x in d):
        assert lo * base[vid].desired_speed <= speed <= hi * base[vid].desired_speed
        assert base[vid].depart_time <= depart <= base[vid].depart_time + 4.0


def test_randomize_needs_a_randomize_table() -> None:
    with pytest.raises(UserError, match=r"needs a \[randomize\] table"):
        make_parallel_env(ROOT / "scenarios" / "oval_two_egos.toml", variant="tprl", randomize=True)
