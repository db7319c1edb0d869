"""The method composed in stock TorchRL, without the project's training loop: a collector that writes
whole episodes into a HER buffer (which updates the normalisers on each write), demo rows mixed into every
batch, TorchRL's DDPGLoss with the Q-filtered BC term, SoftUpdate, and a TorchRL logger.

    python -m recipes.compose --task FetchPickAndPlace-v4 --demos demos/data/pick_and_place_100 --frames 20000
    python -m recipes.compose --task PointGoal --frames 4000       # MuJoCo-free, with its own demo set
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import tyro
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.record import CSVLogger

from torchrl_demo.data import (
    DemoMixReplayBuffer,
    HERSampler,
    NormalizerUpdate,
    PackedTensorStorage,
    load_demo_set,
    make_demo_buffer,
)
from torchrl_demo.envs import DemoStateReset, fetch_reward_fn, make_fetch_env
from torchrl_demo.modules import GoalExploration, make_actor_critic
from torchrl_demo.objectives import torchrl_method_loss, value_bounds
from torchrl_demo.testing import PointGoalEnv, collect_point_demos
from torchrl_demo.trainers import evaluate, update_normalizers


@dataclass
class Args:
    task: str = "PointGoal"
    """a Fetch or stacking task id, or PointGoal (torchrl_demo.testing.PointGoalEnv, no MuJoCo)"""
    demos: str | None = None
    """demo set directory (python -m demos.collect); None with PointGoal: 16 scripted episodes"""
    frames: int = 4000
    """env steps to train for"""
    reset_prob: float = 0.5
    """share of training episodes started from a demonstration state"""
    seed: int = 0
    threads: int = 1
    """torch threads (one per run, as the recipe's runs)"""
    log_dir: str = "runs/compose"


def make_env(args: Args, num_envs: int):
    if args.task == "PointGoal":
        return PointGoalEnv(num_envs=num_envs, max_steps=10)
    import envs  # noqa: F401, PLC0415 (registers the stacking tasks; needs MuJoCo, PointGoal runs without it)

    return make_fetch_env(args.task, num_envs=num_envs, seed=args.seed)


def main(args: Args) -> dict:
    """Trains and returns ``{"success": final success on 20 episodes, "agent_rows": transitions written,
    "normalised_rows": rows the normalisers saw}``."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    base, eval_env = make_env(args, 2), make_env(args, 2)
    T = base.max_steps if args.task == "PointGoal" else base.max_episode_steps
    if args.demos is None:  # the toy task's own scripted demonstrations, with their states for the resets
        episodes = collect_point_demos(PointGoalEnv(num_envs=16, max_steps=T), seed=args.seed + 1, with_states=True)
        states = torch.cat([episodes["sim_state"], episodes["next", "sim_state"][:, -1:]], 1)
        reset = DemoStateReset(states, episodes["next", "achieved_goal"][:, -1], p=args.reset_prob, task=args.task)
    else:
        episodes, _ = load_demo_set(args.demos, task=args.task)
        reset = DemoStateReset.from_demo_set(args.demos, p=args.reset_prob, seed=args.seed)
    env = TransformedEnv(base, reset)
    spec, act = base.observation_spec_unbatched, base.action_spec_unbatched
    policy, actor, critic = make_actor_critic(
        spec["observation"].shape[-1], spec["desired_goal"].shape[-1], act.space.low, act.space.high, hidden=(64, 64)
    )
    reward_fn = base.reward_fn if args.task == "PointGoal" else fetch_reward_fn(args.task)
    sampler = HERSampler(reward_fn)
    agent = TensorDictReplayBuffer(storage=PackedTensorStorage(100_000), sampler=sampler, batch_size=128)
    agent.append_transform(NormalizerUpdate(actor, sampler))  # each collector write refreshes the normalisers
    demos = make_demo_buffer(episodes, reward_fn, batch_size=32)
    update_normalizers(actor, demos.sampler, episodes.reshape(-1))
    mix = DemoMixReplayBuffer(agent, demos, batch_size=128, demo_batch_size=32)
    explore = TensorDictSequential(
        policy, GoalExploration(act.space.low, act.space.high, noise="uniform", noise_scale=0.1, random_eps=0.1)
    )
    collector = Collector(
        env,
        explore,
        frames_per_batch=2 * T,
        total_frames=args.frames,
        replay_buffer=agent,
        replay_write_mode="trajectory",
        auto_register_policy_transforms=False,
    )
    loss, ddpg, target_update = torchrl_method_loss(
        policy,
        critic,
        action_low=act.space.low,
        action_high=act.space.high,
        target_range=value_bounds(reward_fn.reward_range, 0.98),
    )
    optims = [torch.optim.Adam(net.parameters(), lr=1e-3) for net in (actor.net, critic.net)]
    logger = CSVLogger("compose", log_dir=args.log_dir)
    for i, _ in enumerate(collector):  # each iteration: the collector has written 2 whole episodes
        for _ in range(2 * T // 5):
            out = loss(mix.sample())
            for optim in optims:
                optim.zero_grad()
            sum(v for k, v in out.items() if k.startswith("loss_")).backward()
            for optim in optims:
                optim.step()
        target_update.step()
        collector.update_policy_weights_()
        logger.log_scalar("train/bc_accept", float(out["bc_accept"]), step=(i + 1) * 2 * T)
    collector.shutdown()
    success = evaluate(eval_env, policy, 20, T)["success_rate"]
    logger.log_scalar("eval/success_rate", success, step=args.frames)
    print(f"eval/success_rate={success:.3f} after {args.frames} env steps")
    return {"success": success, "agent_rows": len(agent), "normalised_rows": int(actor.obs_norm.count)}


def cli(args: list[str] | None = None) -> Args:
    """The options of ``args`` (default ``sys.argv[1:]``), parsed; nothing is built."""
    return tyro.cli(Args, args=args, prog="python -m recipes.compose", description=__doc__)


if __name__ == "__main__":
    main(cli())
