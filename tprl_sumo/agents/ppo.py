"""PPO trainer (TorchRL: ProbabilisticActor with a categorical head, ValueOperator, GAE, ClipPPOLoss).

The paper's setup (Spinning Up PPO): policy MLP 64-32 tanh, value MLP of the same sizes, policy lr 1e-3 and value
lr 3e-4 (one Adam with two parameter groups = two optimisers, the nets share no parameters), 80 gradient steps
per epoch on minibatches of 46 drawn from the epoch's batch, clip 0.2, gamma 0.99, GAE lambda 0.97, 20000
SIMULATION steps per epoch, advantages normalised over the batch, optional KL early stop (target_kl: once the
full-batch approximate KL exceeds 1.5 x target_kl the epoch's policy steps stop and the value net keeps going).

Sample accounting: one env step is one sample; for tprl / tprl-mean it spans N simulation steps, so an epoch has
ceil(20000 / N) samples (67 for N = 300); for no-skip / period-skip an env step is one simulation step (20000
samples). GAE discounts by `ppo.gamma` per SAMPLE: for tprl that is one decision, the discounting inside the
period already happened in the env (`env.period_gamma`), so it is gamma, not gamma^N.

Several egos: independent PPO with shared parameters. The same nets act for every agent of the group; GAE runs
per agent; only agent-steps that are alive and active (departed, laps not done) enter the loss.

Reads top to bottom: env -> models -> collector -> loss -> optimiser -> logger -> loop. The epoch's minibatch
buffer is rebuilt each epoch (PPO is on-policy). The collector acts through `SampleCategorical`, the same
categorical distribution over the same logits as the loss's ProbabilisticActor, at half the cost per call.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from tprl_sumo.agents.batch import episode_metrics, flat_samples
from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.env_handle import EnvHandle, build_env
from tprl_sumo.agents.policy import build_mlp, mlp_inference, policy_record
from tprl_sumo.agents.rollout_workers import build_collector, collector_nodes
from tprl_sumo.agents.seeding import epoch_seed, seed_everything
from tprl_sumo.agents.training_run import EpochHook, TrainingRun
from tprl_sumo.layout import RunDir
from tprl_sumo.planning.commands import N_COMMANDS

__all__ = ["train_ppo", "make_actor", "SampleCategorical", "acting_policy"]


def make_actor(net: torch.nn.Module, spec: Any, group: str | None = None) -> ProbabilisticActor:
    """Categorical policy over the logits of `net`; keys at the root, or under `group` for the multi-agent env."""
    def k(name: str):
        return name if group is None else (group, name)

    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[k("observation")], out_keys=[k("logits")]),
        in_keys={"logits": k("logits")},
        out_keys=[k("action")],
        spec=spec,
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        log_prob_key=k("action_log_prob"),
    )


class SampleCategorical(TensorDictModuleBase):
    """The collector's acting policy: logits of `net` -> a sampled action and its log-probability.

    The same distribution as `make_actor`'s ProbabilisticActor (which the loss uses) without its per-call
    overhead: about half of the policy time per env step, which counts for no-skip's 20000 env steps an epoch.
    """

    def __init__(self, net: torch.nn.Module, group: str | None = None) -> None:
        super().__init__()
        self.net = net
        self._forward = mlp_inference(net)  # the same logits without the per-layer module calls
        k = (lambda n: n) if group is None else (lambda n: (group, n))
        self.in_keys = [k("observation")]
        self.out_keys = [k("logits"), k("action"), k("action_log_prob")]

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logits, log-probabilities, sampled action) of observations [..., n_obs] (the caller holds no_grad).

        One multinomial draw per observation row from torch's global generator: the random stream of `forward`.
        """
        logits = self._forward(obs)
        logp = torch.log_softmax(logits, dim=-1)
        action = torch.multinomial(logp.reshape(-1, logp.shape[-1]).exp(), 1).reshape(logp.shape[:-1])
        return logits, logp, action

    def act_one(self, obs: torch.Tensor) -> tuple[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """One observation [n_obs] -> (action, per-step outputs for `stack_outputs`), without TensorDicts.

        `agents.direct_collector`'s path: no-skip acts 20000 times an epoch and the TensorDict in and out,
        the module call and the gather per step cost about as much as the MLP. Same draws as `forward`.
        """
        logits = self._forward(obs)
        logp = torch.log_softmax(logits, dim=-1)
        action = torch.multinomial(logp.reshape(1, -1).exp(), 1)  # `sample`'s draw; [1, 1], flattened when stacked
        return int(action), (logits, logp, action)

    def stack_outputs(self, steps: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
                      ) -> dict[str | tuple[str, ...], torch.Tensor]:
        """`act_one`'s outputs of T steps as `forward` would have written them, stacked [T, ...] per out key."""
        logits, logp, action = (torch.stack(col) for col in zip(*steps, strict=True))
        action = action.reshape(-1)
        return {self.out_keys[0]: logits, self.out_keys[1]: action,
                self.out_keys[2]: logp.gather(-1, action.unsqueeze(-1)).squeeze(-1)}  # (a selection: same bits)

    def forward(self, tensordict):
        with torch.no_grad():
            logits, logp, action = self.sample(tensordict.get(self.in_keys[0]))
            tensordict.set(self.out_keys[0], logits)
            tensordict.set(self.out_keys[1], action)
            tensordict.set(self.out_keys[2], logp.gather(-1, action.unsqueeze(-1)).squeeze(-1))
        return tensordict


def acting_policy(envh: EnvHandle, cfg: TrainConfig) -> SampleCategorical:
    """The collector's acting policy over a new policy MLP (the learner's, and each rollout worker's copy)."""
    c = cfg.ppo
    return SampleCategorical(build_mlp(envh.obs_size, N_COMMANDS, c.hidden, c.activation), envh.group)


def approx_kl(policy_net: torch.nn.Module, batch) -> float:
    """Spinning Up's approximate KL, mean(log pi_old - log pi), over the whole epoch batch."""
    with torch.no_grad():
        dist = torch.distributions.Categorical(logits=policy_net(batch["observation"]))
        return float((batch["action_log_prob"] - dist.log_prob(batch["action"])).mean())


def train_ppo(cfg: TrainConfig, run: RunDir, ckpt: dict | None,
              on_epoch: EpochHook | None = None) -> dict[str, Any]:
    """Train PPO into `run` (fresh when `ckpt` is None, else continuing after `ckpt["epoch"]`)."""
    with contextlib.ExitStack() as cleanup:  # closes what was opened, also on errors and Ctrl-C
        return _train_ppo(cfg, run, ckpt, cleanup, on_epoch)


def _train_ppo(cfg: TrainConfig, run: RunDir, ckpt: dict | None, cleanup: contextlib.ExitStack,
               on_epoch: EpochHook | None) -> dict[str, Any]:
    c, r = cfg.ppo, cfg.run
    seed_everything(r.seed)

    # ---- env: one SUMO per worker; epochs start with a reset seeded from (seed, epoch)
    envh: EnvHandle = build_env(cfg)
    cleanup.callback(envh.close)
    torch.set_num_threads(r.torch_threads)
    frames = envh.frames_per_epoch(r.steps_per_epoch)
    g = envh.group

    # ---- models: policy logits MLP and value MLP, both obs -> 64 -> 32 (tanh)
    actor = acting_policy(envh, cfg)  # acts in the env (group keys); rollout workers build the same
    policy_net = actor.net
    value_net = build_mlp(envh.obs_size, 1, c.value_hidden, c.activation)
    critic = ValueOperator(value_net, in_keys=[envh.key("observation")], out_keys=[envh.key("state_value")])
    loss_actor = make_actor(policy_net, envh.action_spec)  # the same nets on flat samples
    loss_critic = ValueOperator(value_net, in_keys=["observation"])

    # ---- collector: one batch = one epoch of env steps
    collector = build_collector(cfg, envh, actor, frames, run, acting_policy)
    cleanup.callback(collector.shutdown)
    batches = iter(collector)

    # ---- loss: GAE per agent on the collected batch, clipped PPO on flat samples
    gae = GAE(gamma=c.gamma, lmbda=c.gae_lambda, value_network=critic, average_gae=False)
    gae.set_keys(reward=envh.key("reward"), done=envh.key("done"), terminated=envh.key("terminated"),
                 value=envh.key("state_value"), advantage=envh.key("advantage"),
                 value_target=envh.key("value_target"))
    loss_module = ClipPPOLoss(loss_actor, loss_critic, clip_epsilon=c.clip, entropy_coeff=c.entropy_coeff,
                              critic_coeff=1.0, loss_critic_type="l2", normalize_advantage=False)

    # ---- optimiser: Spinning Up's two Adams as two parameter groups
    optim = torch.optim.Adam([{"params": policy_net.parameters(), "lr": c.policy_lr},
                              {"params": value_net.parameters(), "lr": c.value_lr}])

    # ---- logger and run state: counters, metrics, checkpoints, recordings, progress (resume: weights and
    #      optimiser here, the RNG states last in book.start)
    book = TrainingRun(cfg, run, envh, ckpt, acting=actor, total_sim_steps=r.epochs * frames * envh.sim_per_env_step,
                       cleanup=cleanup, on_epoch=on_epoch)
    counters = book.counters
    if ckpt is not None:
        policy_net.load_state_dict(ckpt["modules"]["policy"])
        value_net.load_state_dict(ckpt["modules"]["value"])
        optim.load_state_dict(ckpt["modules"]["optim"])

    def record() -> dict[str, Any]:
        return policy_record(policy_net, algo="ppo", variant=cfg.env.variant, scenario=envh.scenario_name,
                             obs_size=envh.obs_size, rule_names=envh.rule_names, hidden=c.hidden,
                             activation=c.activation, epoch=counters.epoch, config=cfg.to_dict())

    def state() -> dict[str, Any]:
        return book.checkpoint({"policy": policy_net.state_dict(), "value": value_net.state_dict(),
                                "optim": optim.state_dict()}, record())

    book.start(state)
    reward_key = ("next",) + ((g, "reward") if g else ("reward",))

    # ---- loop
    while book.epochs_left():
        epoch = book.begin_epoch()
        t_start = time.perf_counter()

        # collect one epoch from a fresh, seeded reset
        collector.set_seed(epoch_seed(r.seed, epoch))
        collector.reset()
        data = next(batches).clone()
        book.collector_nodes = collector_nodes(collector)
        t_collect = time.perf_counter() - t_start
        stats = episode_metrics(data, envh)

        # advantages (GAE per agent, on the learner's reward scale)
        t_update = time.perf_counter()
        if r.reward_scale != 1.0:
            data.set(reward_key, data.get(reward_key) * r.reward_scale)
        with torch.no_grad():
            gae(data)
        samples = flat_samples(data, envh, ["observation", "action", "action_log_prob", "advantage",
                                            "value_target"])
        n = samples.numel()
        if c.normalize_advantage and n > 1:
            adv = samples["advantage"]
            samples.set("advantage", (adv - adv.mean()) / (adv.std() + 1e-8))

        # update: train_iters gradient steps on minibatches of the epoch's samples
        sums = {"loss_policy": 0.0, "loss_value": 0.0, "entropy": 0.0, "clip_fraction": 0.0}
        policy_steps, stop_policy = 0, n == 0
        if n:
            rb = ReplayBuffer(storage=LazyTensorStorage(n), sampler=SamplerWithoutReplacement(drop_last=True),
                              batch_size=min(c.minibatch, n))
            rb.extend(samples)
            for _ in range(c.train_iters):
                if (c.target_kl > 0 and not stop_policy
                        and approx_kl(policy_net, samples) > 1.5 * c.target_kl):
                    stop_policy = True  # Spinning Up: no more policy steps this epoch; value goes on
                out = loss_module(rb.sample())
                loss = out["loss_critic"]
                if not stop_policy:
                    loss = loss + out["loss_objective"] + out["loss_entropy"]
                    policy_steps += 1
                    sums["loss_policy"] += out["loss_objective"].item()
                    sums["entropy"] += out["entropy"].item()
                    sums["clip_fraction"] += out["clip_fraction"].item()
                sums["loss_value"] += out["loss_critic"].item()
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if c.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(policy_net.parameters(), c.max_grad_norm)
                    torch.nn.utils.clip_grad_norm_(value_net.parameters(), c.max_grad_norm)
                optim.step()
                counters.grad_steps += 1
        collector.update_policy_weights_()
        kl = approx_kl(policy_net, samples) if n else float("nan")
        t_update = time.perf_counter() - t_update

        # log and checkpoint
        ps = max(policy_steps, 1)
        book.end_epoch(stats, data.numel(), t_collect, t_update,
                       {"loss_policy": sums["loss_policy"] / ps if policy_steps else math.nan,
                        "loss_value": sums["loss_value"] / c.train_iters if n else math.nan,
                        "entropy": sums["entropy"] / ps if policy_steps else math.nan,
                        "clip_fraction": sums["clip_fraction"] / ps if policy_steps else math.nan,
                        "kl": kl, "policy_steps": policy_steps})

    # ---- final policy
    return book.finish(record())
