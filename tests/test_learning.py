"""Learning tests that need no MuJoCo: the method against its ablations on :class:`PointGoalEnv`.

Each run is the library's loop as ``recipes/train.py`` composes it, on a pure-torch goal env:
collect whole episodes with the exploring policy -> write them to a :class:`HERSampler` buffer
-> refresh the normalisers from relabelled samples -> ``update`` (agent rows, plus demo rows
from :func:`make_demo_buffer`, mixed by a :class:`DemoMixReplayBuffer`) and one target update; then ONE
deterministic evaluation of the final policy on ``EVAL_EPISODES`` fresh episodes (no best of
noisy epoch evaluations). Methods are compared seed by seed, at the same budget.

Every random stream is seeded, as in the recipe, from ``SeedTree(seed)``: network
initialisation (torch's global generator), the training and evaluation envs and the demo
collection (each env's own generator), exploration noise, and the agent and demo buffers'
sampling and relabelling (one ``torch.Generator`` each). ``test_training_is_reproducible``
checks that a seed gives identical weights.

The budgets are a few hundred updates (a run takes about 2-4 s on one core of this machine when
it is not crowded); each test's docstring says what was measured over more seeds than it uses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_demo.data import DemoMixReplayBuffer, HERSampler
from torchrl_demo.data.demos import make_demo_buffer
from torchrl_demo.modules import GoalExploration, make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, value_bounds
from torchrl_demo.testing import PointGoalEnv, collect_point_demos
from torchrl_demo.trainers import DDPGOptimizers, SeedTree, evaluate, split_episodes, update, update_normalizers

EVAL_EPISODES = 100


@dataclass(frozen=True)
class Setup:
    """The task and the fixed budget of one learning run (the methods of a test share it)."""

    # PointGoalEnv: a point in [-1, 1]^dim moved by at most step_size per axis and step, sparse
    # reward within threshold of the goal, truncated after max_steps
    dim: int = 2
    max_steps: int = 10
    step_size: float = 0.2
    threshold: float = 0.1
    # budget: cycles x (num_envs episodes, then updates_per_cycle gradient steps and a target update)
    cycles: int = 20
    num_envs: int = 16
    updates_per_cycle: int = 20
    batch_size: int = 256
    # demonstrations (methods "ours" and "no_bc"): demo episodes, and demo rows per batch (N_D)
    num_demos: int = 50
    demo_batch_size: int = 64
    # agent: small networks, a higher learning rate and a faster target than baselines' (1e-3,
    # polyak 0.95), so that a few hundred updates are enough
    hidden: tuple[int, ...] = (64, 64)
    lr: float = 3e-3
    gamma: float = 0.98
    polyak: float = 0.9
    action_l2: float = 1.0  # baselines'
    noise_scale: float = 0.2
    random_eps: float = 0.3
    her_k: float = 4

    def env(self, num_envs: int) -> PointGoalEnv:
        return PointGoalEnv(
            num_envs=num_envs,
            dim=self.dim,
            max_steps=self.max_steps,
            step_size=self.step_size,
            threshold=self.threshold,
        )


def loss_options(setup: Setup, method: str, reward_range: tuple[float, float]) -> dict:
    """Every option of :class:`GoalDDPGLoss`, explicitly, for ``method`` (as recipes/presets.py)."""
    weights = {
        # DDPG + HER, no demonstrations
        "her": dict(lambda_rl=1.0, lambda_bc=0.0, q_filter=False),
        # the paper's method: lambda_rl = 1e-3, lambda_bc = 1 / N_D, Q-filter
        "ours": dict(lambda_rl=1e-3, lambda_bc=1.0 / setup.demo_batch_size, q_filter=True),
        # ablation No BC: the same demo rows replayed (and relabelled), no BC term
        "no_bc": dict(lambda_rl=1.0, lambda_bc=0.0, q_filter=False),
    }[method]
    return dict(
        gamma=setup.gamma,
        target_range=value_bounds(reward_range, setup.gamma),
        action_l2=setup.action_l2,
        polyak=setup.polyak,
        bc_reduction="sum",
        **weights,
    )


def train(
    setup: Setup, *, seed: int, method: str, k: float | None = None, eval_episodes: int = EVAL_EPISODES
) -> tuple[float, GoalDDPGLoss]:
    """One run of ``method`` ("her", "ours" or "no_bc") with HER ratio ``k`` (default
    ``setup.her_k``; ``k=0``: no relabelling). Returns the final policy's deterministic success
    rate over ``eval_episodes`` fresh episodes, and the trained loss module."""
    k = setup.her_k if k is None else k
    seeds = SeedTree(seed)
    torch.manual_seed(seeds.int_seed("init"))
    env = setup.env(setup.num_envs)
    env.set_seed(seeds.int_seed("train_env"))
    eval_env = setup.env(eval_episodes)
    eval_env.set_seed(seeds.int_seed("eval_env"))
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    policy, actor, critic = make_actor_critic(obs_dim, setup.dim, low, high, hidden=setup.hidden)
    exploration = GoalExploration(
        low,
        high,
        noise="gaussian",
        noise_scale=setup.noise_scale,
        random_eps=setup.random_eps,
        generator=seeds.generator("explore"),
    )
    explore_policy = TensorDictSequential(policy, exploration)
    loss = GoalDDPGLoss(actor, critic, **loss_options(setup, method, env.reward_fn.reward_range))
    optim = DDPGOptimizers.adam(loss, actor_lr=setup.lr, critic_lr=setup.lr)
    sampler = HERSampler(env.reward_fn, strategy="future", k=k)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(setup.cycles * setup.num_envs * setup.max_steps),
        sampler=sampler,
        batch_size=setup.batch_size,
        generator=seeds.generator("replay"),
    )
    demos, demo_rows = None, 0
    if method in ("ours", "no_bc"):
        episodes = collect_point_demos(setup.env(setup.num_demos), seed=seeds.int_seed("demos"))
        demos = make_demo_buffer(
            episodes,
            env.reward_fn,
            batch_size=setup.demo_batch_size,
            strategy="future",
            k=k,
            generator=seeds.generator("demo_replay"),
        )
        demo_rows = setup.demo_batch_size
        # demos feed the normaliser too, as in baselines
        update_normalizers(actor, demos.sampler, episodes.reshape(-1))
    mix = DemoMixReplayBuffer(buffer, demos, batch_size=setup.batch_size, demo_batch_size=demo_rows)
    for _ in range(setup.cycles):
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            batch = env.rollout(setup.max_steps, explore_policy, break_when_any_done=False)  # [num_envs, T]
        episodes = split_episodes(batch)
        buffer.extend(episodes)
        update_normalizers(actor, sampler, episodes)
        update(loss, optim, mix, setup.updates_per_cycle)
    success = evaluate(eval_env, policy, eval_episodes, setup.max_steps)["success_rate"]
    return success, loss


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# 10 steps of at most 0.2 per axis, success within 0.1 of the goal (a random policy ends there in
# 0.8 % of the episodes); 20 cycles x 20 updates. action_l2 = 0 so that the RL optimum is to
# end on the goal: with baselines' 1.0, DDPG+HER stops short of many goals here (0.40-0.44 on seeds
# 0-3, measured), which says nothing about relabelling.
HER_SETUP = Setup(cycles=20, action_l2=0.0)
HER_SEEDS = (0, 1)


def test_her_beats_no_relabelling():
    """DDPG+HER (k=4) against DDPG without relabelling (k=0), same budget and seeds.

    Measured on seeds 0-15 (final policy, 100 episodes): HER 1.00 on every seed, k=0 0.00-0.04.
    Learning curves on seeds 0-9: HER passes 0.8 after 9-14 of its 20 cycles.
    """
    for seed in HER_SEEDS:
        her, _ = train(HER_SETUP, seed=seed, method="her", k=4)
        plain, _ = train(HER_SETUP, seed=seed, method="her", k=0)
        assert her >= 0.9 and plain <= 0.2, f"seed {seed}: HER {her:.2f}, no relabelling {plain:.2f}"


# 20 steps of at most 0.1 per axis: the time limit leaves no slack (the farthest goals need all 20
# full steps), 20 cycles x 20 updates, baselines' action_l2 = 1.
DEMO_SETUP = Setup(max_steps=20, step_size=0.1, cycles=20)
DEMO_SEEDS = (0, 1)


def test_q_filtered_bc_beats_no_bc():
    """The method (lambda_rl=1e-3, lambda_bc=1/N_D, Q-filter) against No BC (the same demo rows
    replayed and relabelled, lambda_rl=1, no BC term), same budget, seeds and demos.

    Measured on seeds 0-15 (final policy, 100 episodes): ours 0.94-1.00, No BC 0.13-0.44, the
    smallest gap on a seed 0.54. Learning curves: ours passes 0.8 after 10-14 of its 20 cycles (seeds
    0-5); No BC stays below 0.4 up to 25 cycles (seeds 0-9). The method with its BC term dropped
    (lambda_bc=0 with lambda_rl=1e-3, as baselines' silently overwritten BC loss) gets 0.31-0.33
    on seeds 0-2: this test catches that.

    Where the gap comes from: the demonstrator takes full, exact steps; the RL actor trades step
    length against the action penalty and stops short of far goals, while the BC term, once the
    Q-filter accepts demo actions, pulls the policy to the demonstrator's. With action_l2 = 0 the gap
    is one of speed only (on 12 seeds ours passes 0.8 after 10-16 cycles, No BC passes 0.5 after 15-24
    cycles or not within 25): too close to hold on every seed at one fixed budget.
    """
    for seed in DEMO_SEEDS:
        ours, _ = train(DEMO_SETUP, seed=seed, method="ours")
        no_bc, _ = train(DEMO_SETUP, seed=seed, method="no_bc")
        assert ours >= 0.8 and ours - no_bc >= 0.3, f"seed {seed}: ours {ours:.2f}, No BC {no_bc:.2f}"


def test_training_is_reproducible():
    """A seed gives the same weights and the same evaluation (every stream is seeded); another
    seed gives other weights."""
    short = replace(DEMO_SETUP, cycles=2, updates_per_cycle=5)
    runs = [train(short, seed=s, method="ours", eval_episodes=20) for s in (3, 3, 4)]
    weights = [torch.cat([p.flatten() for p in loss.parameters()]) for _, loss in runs]
    assert torch.equal(weights[0], weights[1]) and runs[0][0] == runs[1][0]
    assert not torch.equal(weights[0], weights[2])
