"""Collection on Ray (torchrl_demo/collectors/ray.py): a local head on 127.0.0.1 with 2 workers.

One collector serves the main test (each worker's start imports torch, torchrl and MuJoCo: the
slow part). Its batches are checked against two references that share no code with it:

* every episode's identity, its first (achieved goal, desired goal) pair, which depends only on
  the env's seed and on how many resets came before (Fetch's resets draw from the env's own
  generator; steps never do), replayed by plain gymnasium envs: the buffer holds each expected
  episode exactly once (a loss, a duplicate or a worker on another's seeds fails);
* each worker's transitions, against TorchRL's in-process ``Collector`` on the same env
  constructor with a copy of the learner's policy whose generator has the worker's exploration
  seed, given the learner's new weights at the same points: equal actions mean the worker drew
  its own noise and acted with the learner's weights AND normaliser statistics after every
  ``update_policy_weights_()``: after a change of the normaliser statistics alone, then after a
  training cycle of the recipe's steps (each change is checked to move the actions, so a stale
  copy could not pass).
"""

from __future__ import annotations

import collections
import copy

import gymnasium as gym
import pytest
import ray
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer

from torchrl_demo.collectors import make_ray_collector, ray_init_config, worker_env_fns, worker_explore_seeds
from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.envs import fetch_reward_fn, make_fetch_env
from torchrl_demo.envs.fetch import register_fetch_envs
from torchrl_demo.modules import GoalExploration, make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, value_bounds
from torchrl_demo.trainers import DDPGOptimizers, SeedTree, split_episodes, update, update_normalizers

pytestmark = pytest.mark.mujoco

TASK, WORKERS, N_ENVS, T, BATCHES = "FetchPush-v4", 2, 2, 50, 3
FRAMES = WORKERS * N_ENVS * T  # one episode per env per batch


@pytest.fixture
def ray_down():
    """Whatever a test starts, Ray is down after it (the collector's own shutdown is tested too)."""
    yield
    if ray.is_initialized():
        ray.shutdown()


def _explore_policy(env, seeds: SeedTree):
    obs, act = env.observation_spec_unbatched, env.action_spec_unbatched
    policy, actor, critic = make_actor_critic(
        obs["observation"].shape[-1], obs["desired_goal"].shape[-1], act.space.low, act.space.high, hidden=(32, 32)
    )
    exploration = GoalExploration(act.space.low, act.space.high, random_eps=0.3, generator=seeds.generator("explore"))
    return TensorDictSequential(policy, exploration), actor, critic


def _identities(first_rows) -> list[tuple[float, ...]]:
    """An episode's identity: its first achieved goal (the object) and desired goal, exactly."""
    goals = torch.cat([first_rows["achieved_goal"], first_rows["desired_goal"]], -1)
    return [tuple(row) for row in goals.tolist()]


def _expected_identities(seeds: list[int], episodes: int) -> list[tuple[float, ...]]:
    """The same, from plain gymnasium envs reset with each copy's seed, then ``episodes - 1`` times more."""
    register_fetch_envs()
    out = []
    for seed in seeds:
        env = gym.make(TASK)
        obs, _ = env.reset(seed=seed)
        for _ in range(episodes):
            goals = torch.cat([torch.as_tensor(obs["achieved_goal"]), torch.as_tensor(obs["desired_goal"])]).float()
            out.append(tuple(goals.tolist()))
            obs, _ = env.reset()
        env.close()
    return out


def _learner_step(cycle: int, episodes, sampler, loss, optim, buffer) -> None:
    """What the learner changes between batches: after batch 0 the normaliser statistics only (as
    the recipe's update_normalizers does), after batch 1 a training cycle of the recipe (the
    normalisers, then gradient steps on HER batches of the buffer and a target update)."""
    update_normalizers(loss.actor, sampler, episodes)
    if cycle >= 1:
        update(loss, optim, buffer, 10)


def test_two_workers_every_episode_once_own_streams_and_fresh_weights(ray_down):
    torch.set_num_threads(1)
    seeds = SeedTree(11)
    env_fns = worker_env_fns(TASK, seeds=seeds, num_workers=WORKERS, num_envs=N_ENVS)
    explore_seeds = worker_explore_seeds(seeds, WORKERS)
    probe = make_fetch_env(TASK, num_envs=N_ENVS)
    learner_policy, actor, critic = _explore_policy(probe, seeds)
    probe.close()
    # each worker's in-process reference, built before the learner's policy changes
    references = []
    for w in range(WORKERS):
        ref_policy = copy.deepcopy(learner_policy)
        ref = Collector(
            env_fns[w](), ref_policy, frames_per_batch=FRAMES // WORKERS, total_frames=-1, auto_register_policy_transforms=False
        )
        # seeded after the collector is built (its construction runs the policy once), as make_ray_collector does
        ref_policy[1].generator = torch.Generator().manual_seed(explore_seeds[w])
        references.append((ref_policy, ref))
    reward_fn = fetch_reward_fn(TASK)
    loss = GoalDDPGLoss(actor, critic, gamma=0.98, target_range=value_bounds(reward_fn.reward_range, 0.98), lambda_bc=0.0)
    optim = DDPGOptimizers.adam(loss, actor_lr=1e-2, critic_lr=1e-2)  # large steps: 10 of them move the actions
    sampler = HERSampler(reward_fn, strategy="future", k=4)
    buffer = TensorDictReplayBuffer(
        storage=PackedTensorStorage(10_000), sampler=sampler, batch_size=64, generator=torch.Generator().manual_seed(0)
    )

    collector = make_ray_collector(
        env_fns,
        learner_policy,
        frames_per_batch=FRAMES,
        total_frames=FRAMES * BATCHES,
        num_workers=WORKERS,
        episode_frames=N_ENVS * T,
        explore_seeds=explore_seeds,
    )
    assert ray.is_initialized() and ray.cluster_resources().get("CPU") == WORKERS + 1
    assert len(ray.nodes()) == 1  # a head of its own on this machine, not a cluster found elsewhere
    ref_iters = [iter(c) for _, c in references]
    batches = []
    try:
        for k, batch in enumerate(collector):
            assert batch.shape == (WORKERS, N_ENVS, T)  # sync: every worker's share, stacked in worker order
            episodes = split_episodes(batch)  # raises unless every env's row ends an episode
            buffer.extend(episodes)
            batches.append(batch)
            for w, (ref_policy, _) in enumerate(references):
                ref = next(ref_iters[w])
                for key in ("observation", "desired_goal", "action", ("next", "observation"), ("next", "reward")):
                    torch.testing.assert_close(batch[w][key], ref[key], msg=f"worker {w}, batch {k}, {key}")
            if k < BATCHES - 1:
                inputs = (episodes["observation"], episodes["desired_goal"])
                old_actor = copy.deepcopy(actor)
                _learner_step(k, episodes, sampler, loss, optim, buffer)
                with torch.no_grad():
                    moved = actor(*inputs) - old_actor(*inputs)
                assert moved.abs().max() > 1e-2, "the learner's change must move the actions (else a stale worker passes)"
                for ref_policy, _ in references:  # the reference gets the learner's new state, its generator goes on
                    ref_policy.load_state_dict(learner_policy.state_dict())
                collector.update_policy_weights_()
        assert len(batches) == BATCHES
    finally:
        collector.shutdown()
        for _, c in references:
            c.shutdown()
    assert not ray.is_initialized()  # the head this collector started is gone with it

    # every collected episode is in the buffer exactly once, and nothing else is
    assert len(buffer) == FRAMES * BATCHES
    rows = buffer[:]
    starts = rows[::T]
    assert bool(rows[T - 1 :: T]["next", "done"].all()) and int(rows["next", "done"].sum()) == WORKERS * N_ENVS * BATCHES
    episode_goals = rows["desired_goal"].reshape(-1, T, 3)
    assert bool((episode_goals == episode_goals[:, :1]).all())  # each block of T rows is one episode
    per_worker = [_expected_identities(fn.keywords["seed"], BATCHES) for fn in env_fns]
    assert collections.Counter(_identities(starts)) == collections.Counter(per_worker[0] + per_worker[1])
    # the workers' episodes differ: no task and no action sequence in common
    assert not set(per_worker[0]) & set(per_worker[1])
    assert len(set(per_worker[0] + per_worker[1])) == WORKERS * N_ENVS * BATCHES
    for batch in batches:
        assert not torch.allclose(batch[0]["action"], batch[1]["action"])
    # HER samples from those episodes as from the in-process collector's
    sample = buffer.sample()
    assert sample.shape == (64,) and bool(torch.isfinite(sample["next", "reward"]).all())


def test_bad_settings_are_refused_before_ray_starts():
    """Among them a generator pickled to every worker, which would draw the same noise on all of them."""
    seeds = SeedTree(0)
    probe = make_fetch_env(TASK, num_envs=1)
    policy, _, _ = _explore_policy(probe, seeds)
    probe.close()
    fns = worker_env_fns(TASK, seeds=seeds, num_workers=2, num_envs=1)
    kwargs = dict(frames_per_batch=2 * T, total_frames=4 * T, num_workers=2, episode_frames=T)
    with pytest.raises(ValueError, match="explore_seeds"):
        make_ray_collector(fns, policy, **kwargs)
    with pytest.raises(ValueError, match="one per worker"):
        make_ray_collector(fns[:1], policy, **kwargs, explore_seeds=[1, 2])
    with pytest.raises(ValueError, match="whole episodes"):
        make_ray_collector(fns, policy, **{**kwargs, "frames_per_batch": 3 * T}, explore_seeds=[1, 2])
    with pytest.raises(ValueError, match="3 explore_seeds for num_workers=2"):
        make_ray_collector(fns, policy, **kwargs, explore_seeds=[1, 2, 3])
    with pytest.raises(ValueError, match="total_frames must be >= 1"):  # RayCollector would yield nothing
        make_ray_collector(fns, policy, **{**kwargs, "total_frames": -1}, explore_seeds=[1, 2])
    with pytest.raises(ValueError, match=r"tensors on \['meta'\].*CPU copy"):  # e.g. a learner's policy on cuda
        make_ray_collector(fns, copy.deepcopy(policy).to("meta"), **kwargs, explore_seeds=[1, 2])
    assert not ray.is_initialized()  # every refusal came before Ray was started


def test_worker_env_seeds_are_disjoint_copy_ranges():
    seeds = SeedTree(5)
    fns = worker_env_fns(TASK, seeds=seeds, num_workers=3, num_envs=2, segment=4)
    assert [fn.keywords["seed"] for fn in fns] == [seeds.env_seeds("train_env", 6, 4)[2 * w : 2 * w + 2] for w in range(3)]
    assert fns[0].keywords["seed"] == seeds.env_seeds("train_env", 2, 4)  # one worker = the in-process streams
    assert worker_explore_seeds(seeds, 2, 4) == [seeds.int_seed("explore", 4, 0), seeds.int_seed("explore", 4, 1)]


def test_each_worker_gets_its_own_demo_reset_stream():
    from torchrl_demo.envs import DemoStateReset

    reset = DemoStateReset(torch.zeros(2, 3, 4), torch.zeros(2, 3), p=0.5, task=TASK, seed=9)
    fns = worker_env_fns(TASK, seeds=SeedTree(0), num_workers=2, num_envs=1, demo_reset=reset)
    given = [fn.keywords["demo_reset"] for fn in fns]
    assert [d.seed for d in given] == [reset.for_worker(0).seed, reset.for_worker(1).seed]
    assert given[0].seed != given[1].seed and reset.seed not in (given[0].seed, given[1].seed)


@pytest.mark.parametrize("address", ["auto", "10.0.0.1:6379", "ray://head.local:10001"])
def test_cluster_addresses(address):
    assert ray_init_config(address, num_cpus=3) == {"address": address, "log_to_driver": False}


@pytest.mark.parametrize("address", ["", "10.0.0.1", "http://10.0.0.1:6379", "ray://head", "host:port"])
def test_bad_addresses_are_named(address):
    with pytest.raises(ValueError, match="expected 'auto', 'HOST:PORT'"):
        ray_init_config(address, num_cpus=3)


def test_local_head_config():
    cfg = ray_init_config(None, num_cpus=3)
    assert cfg == {"address": "local", "num_cpus": 3, "include_dashboard": False, "log_to_driver": False}
