"""Double DQN trainer (TorchRL: QValueActor, EGreedyModule, DQNLoss(double_dqn, delay_value), replay buffer).

The paper compares Double DQN with PPO on the same four variants but gives no table; the defaults here are
documented in the config (Q MLP 64-32 tanh like the PPO nets, Adam 1e-3, Huber TD loss, soft target updates,
epsilon annealed linearly over simulation steps, uniform replay of 100k samples).

Sample accounting as PPO: an epoch is ceil(steps_per_epoch / sim steps per env step) env steps (= samples), here
collected in chunks of `ddqn.collect_sim_steps` simulation steps (an epoch is a whole number of chunks, so it
may be up to one chunk longer); after each chunk, `updates_per_sample` gradient steps per new sample, at most
`max_updates_per_chunk` (once the buffer holds `learning_starts`), and epsilon steps down. The cap bounds the
update cost per simulated second: tprl stores ~7 samples per 2000-step chunk, no-skip 2000. The TD target
discounts by `ddqn.gamma` per sample
(for tprl one decision; the in-period discount happened in the env).

Several egos: one shared Q net; each alive and active agent-step is a transition.

Reads top to bottom: env -> models -> collector -> buffer -> loss -> optimiser -> logger -> loop.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import EGreedyModule, QValueActor, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from tprl_sumo.agents.batch import episode_metrics, flat_samples
from tprl_sumo.agents.config import TrainConfig
from tprl_sumo.agents.env_handle import EnvHandle, build_env
from tprl_sumo.agents.policy import build_mlp, policy_record
from tprl_sumo.agents.rollout_workers import build_collector, collector_nodes
from tprl_sumo.agents.seeding import epoch_seed, seed_everything
from tprl_sumo.agents.training_run import EpochHook, TrainingRun
from tprl_sumo.layout import RunDir
from tprl_sumo.planning.commands import N_COMMANDS

__all__ = ["train_ddqn"]


def train_ddqn(cfg: TrainConfig, run: RunDir, ckpt: dict | None,
               on_epoch: EpochHook | None = None) -> dict[str, Any]:
    """Train Double DQN into `run` (fresh when `ckpt` is None, else continuing after `ckpt["epoch"]`)."""
    with contextlib.ExitStack() as cleanup:  # closes what was opened, also on errors and Ctrl-C
        return _train_ddqn(cfg, run, ckpt, cleanup, on_epoch)


def acting_policy(envh: EnvHandle, cfg: TrainConfig) -> TensorDictSequential:
    """The collector's acting policy over a new Q MLP (the learner's, and each rollout worker's copy)."""
    d = cfg.ddqn
    q_net = build_mlp(envh.obs_size, N_COMMANDS, d.hidden, d.activation)
    anneal_frames = math.ceil(d.eps_anneal_sim_steps / envh.sim_per_env_step)
    egreedy = EGreedyModule(envh.collection_action_spec, eps_init=d.eps_init, eps_end=d.eps_end,
                            annealing_num_steps=anneal_frames, action_key=envh.key("action"))
    acting = TensorDictSequential(
        TensorDictModule(q_net, in_keys=[envh.key("observation")], out_keys=[envh.key("action_value")]),
        QValueModule(action_value_key=envh.key("action_value"), spec=envh.action_spec,
                     out_keys=[envh.key("action"), envh.key("action_value"), envh.key("chosen_action_value")]),
    )
    policy = TensorDictSequential(acting, egreedy)
    policy.__dict__.update(q_net=q_net, egreedy=egreedy)  # plain attributes: not registered twice as submodules
    return policy


def _train_ddqn(cfg: TrainConfig, run: RunDir, ckpt: dict | None, cleanup: contextlib.ExitStack,
                on_epoch: EpochHook | None) -> dict[str, Any]:
    d, r = cfg.ddqn, cfg.run
    seed_everything(r.seed)

    # ---- env
    envh: EnvHandle = build_env(cfg)
    cleanup.callback(envh.close)
    torch.set_num_threads(r.torch_threads)
    frames = envh.frames_per_epoch(r.steps_per_epoch)
    n_chunks = math.ceil(frames / envh.frames_per_epoch(d.collect_sim_steps))
    chunk = envh.frames_per_epoch(math.ceil(frames / n_chunks) * envh.sim_per_env_step)  # env steps per chunk

    # ---- models: one Q MLP; acting = greedy Q + epsilon-greedy; the loss sees the same net on flat samples
    policy = acting_policy(envh, cfg)  # rollout workers build the same
    q_net, egreedy = policy.q_net, policy.egreedy
    q_actor = QValueActor(q_net, in_keys=["observation"], spec=envh.action_spec)

    # ---- collector: one batch = one chunk
    collector = build_collector(cfg, envh, policy, chunk, run, acting_policy)
    cleanup.callback(collector.shutdown)
    batches = iter(collector)

    # ---- buffer: uniform replay of flat transitions
    buffer = ReplayBuffer(storage=LazyTensorStorage(d.buffer_size), batch_size=d.batch_size)

    # ---- loss: double DQN (online net picks, delayed target net evaluates) and the target updater
    loss_module = DQNLoss(q_actor, action_space=envh.action_spec, double_dqn=True, delay_value=True,
                          loss_function=d.loss)
    loss_module.make_value_estimator(gamma=d.gamma)
    updater = SoftUpdate(loss_module, tau=d.tau) if d.target_update == "soft" else \
        HardUpdate(loss_module, value_network_update_interval=1)

    # ---- optimiser
    optim = torch.optim.Adam(q_net.parameters(), lr=d.lr)

    # ---- logger and run state: counters, metrics, checkpoints, recordings, progress (resume: weights, target,
    #      optimiser, epsilon, buffer here, the RNG states last in book.start)
    book = TrainingRun(cfg, run, envh, ckpt, acting=policy,
                       total_sim_steps=r.epochs * n_chunks * chunk * envh.sim_per_env_step, cleanup=cleanup,
                       on_epoch=on_epoch)
    counters = book.counters
    if ckpt is not None:
        m = ckpt["modules"]
        q_net.load_state_dict(m["q"])
        loss_module.load_state_dict(m["loss"])
        optim.load_state_dict(m["optim"])
        egreedy.load_state_dict(m["egreedy"])
        if m["buffer"] is not None:
            buffer.load_state_dict(m["buffer"])

    def record() -> dict[str, Any]:
        return policy_record(q_net, algo="ddqn", variant=cfg.env.variant, scenario=envh.scenario_name,
                             obs_size=envh.obs_size, rule_names=envh.rule_names, hidden=d.hidden,
                             activation=d.activation, epoch=counters.epoch, config=cfg.to_dict())

    def state() -> dict[str, Any]:
        return book.checkpoint({"q": q_net.state_dict(), "loss": loss_module.state_dict(),
                                "optim": optim.state_dict(), "egreedy": egreedy.state_dict(),
                                "buffer": buffer.state_dict() if len(buffer) else None}, record())

    book.start(state)

    # ---- loop
    while book.epochs_left():
        epoch = book.begin_epoch()
        t_collect = t_update = 0.0
        td_sum, q_sum, n_upd = 0.0, 0.0, 0

        collector.set_seed(epoch_seed(r.seed, epoch))
        collector.reset()
        parts = []
        for _ in range(n_chunks):
            # collect one chunk, store its transitions, anneal epsilon
            t0 = time.perf_counter()
            data = next(batches).clone()
            book.collector_nodes = collector_nodes(collector)
            parts.append(data)
            t_collect += time.perf_counter() - t0
            t0 = time.perf_counter()
            trans = flat_samples(data, envh, ["observation", "action"],
                                 next_keys=("observation", "reward", "done", "terminated"))
            if r.reward_scale != 1.0:
                trans.set(("next", "reward"), trans.get(("next", "reward")) * r.reward_scale)
            if trans.numel():
                buffer.extend(trans)
            egreedy.step(data.numel())

            # gradient steps on replayed minibatches
            if len(buffer) >= max(d.learning_starts, 1):
                n_updates = math.ceil(d.updates_per_sample * trans.numel())
                if d.max_updates_per_chunk:
                    n_updates = min(n_updates, d.max_updates_per_chunk)
                for _ in range(n_updates):
                    batch = buffer.sample()
                    loss = loss_module(batch)["loss"]
                    optim.zero_grad(set_to_none=True)
                    loss.backward()
                    if d.max_grad_norm > 0:
                        torch.nn.utils.clip_grad_norm_(q_net.parameters(), d.max_grad_norm)
                    optim.step()
                    counters.grad_steps += 1
                    if d.target_update == "soft" or counters.grad_steps % d.hard_update_period == 0:
                        updater.step()
                    td_sum += loss.item()
                    with torch.no_grad():
                        q_sum += float(q_net(batch["observation"]).max(-1).values.mean())
                    n_upd += 1
            collector.update_policy_weights_()
            t_update += time.perf_counter() - t0

        data = torch.cat(parts, dim=data.ndim - 1)
        stats = episode_metrics(data, envh)

        # log and checkpoint
        book.end_epoch(stats, data.numel(), t_collect, t_update,
                       {"loss_td": td_sum / n_upd if n_upd else math.nan,
                        "q_mean": q_sum / n_upd if n_upd else math.nan, "epsilon": float(egreedy.eps)})

    # ---- final policy
    return book.finish(record())
