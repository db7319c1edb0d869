"""HERSampler behind a real TorchRL ``Collector`` writing the buffer.

What torchrl 0.15's ``Collector(env, policy, replay_buffer=rb, ...)`` writes:

* default (``replay_write_mode=None`` / ``"rollout"``): every batch ``[n_envs, frames/n_envs]``
  is one ``extend``; a 1-dimensional storage then holds each env's slice as one item, episodes
  run across items and batches. HER cannot relabel that: it must refuse, naming the mode to use;
* ``replay_write_mode="trajectory"`` (and ``trajs_per_batch=k`` with a buffer): complete
  episodes as flat rows, ``("collector", "traj_ids")`` constant within each;
* ``trajs_per_batch=k`` without a buffer yields batches: ``traj_format="padded"`` pads each
  trajectory to the longest (``("collector", "mask")``), ``"cat"`` concatenates them flat.

The env terminates an episode when it reaches its goal, so episodes have different lengths and
episodes of the two envs finish at different steps. A relabelled goal must be the next achieved
goal of a step at or after the sampled one, in the same trajectory.
"""

import warnings

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import RandomPolicy

from torchrl_demo.data import HERSampler
from torchrl_demo.envs import SparseGoalReward
from torchrl_demo.testing import PointGoalEnv

MAX_STEPS = 12
TRAJ = ("collector", "traj_ids")


class StopAtGoal(PointGoalEnv):
    """PointGoalEnv whose episode terminates when the goal is reached (variable lengths)."""

    def _step(self, tensordict):
        out = super()._step(tensordict)
        reached = out["is_success"].bool().reshape(out["terminated"].shape)
        out["terminated"] = reached
        out["done"] = out["done"] | reached
        return out


def make_env(num_envs=2, seed=0):
    env = StopAtGoal(num_envs=num_envs, max_steps=MAX_STEPS, step_size=0.3, threshold=0.4)
    env.set_seed(seed)
    return env


def her_buffer(capacity=5000):
    sampler = HERSampler(SparseGoalReward(0.4), strategy="future", k=4)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=sampler, batch_size=4096)


def step_of(td: TensorDictBase) -> torch.Tensor:
    return (td["observation"][..., -1] * MAX_STEPS).round().long()  # observation ends with t / max_steps


def check_goals_from_own_future(rb):
    """Every relabelled goal is ("next", "achieved_goal") of a step >= t of the same trajectory,
    read from the stored rows; the reward is recomputed from it."""
    stored = rb.storage.get(torch.arange(len(rb)))
    future = {}  # traj id -> {step: next achieved goal}
    for tid, t, g in zip(stored[TRAJ].tolist(), step_of(stored).tolist(), stored["next", "achieved_goal"]):
        future.setdefault(tid, {})[t] = g
    batch = rb.sample()
    m = batch["her_relabelled"]
    assert 0.75 < m.float().mean() < 0.85
    for tid, t, goal in zip(batch[TRAJ][m].tolist(), step_of(batch)[m].tolist(), batch["desired_goal"][m]):
        steps = [s for s, g in future[tid].items() if torch.equal(g, goal)]
        assert steps and max(steps) >= t, f"goal of traj {tid} step {t} is not from its own future"
    expected = SparseGoalReward(0.4)(batch["next", "achieved_goal"], batch["desired_goal"])
    assert torch.equal(batch["next", "reward"].squeeze(-1), expected)
    return stored


def lengths(stored):
    return torch.unique_consecutive(stored[TRAJ], return_counts=True)[1]


def run(collector):
    for _ in collector:
        pass
    collector.shutdown()


def test_trajectory_write_mode():
    rb = her_buffer()
    run(
        Collector(
            make_env(),
            RandomPolicy(make_env().action_spec),
            frames_per_batch=14,
            total_frames=420,
            replay_buffer=rb,
            replay_write_mode="trajectory",
        )
    )
    stored = check_goals_from_own_future(rb)
    assert len(set(lengths(stored).tolist())) > 3, "the fixture should have episodes of many lengths"


def test_trajs_per_batch_with_a_buffer_writes_trajectories():
    rb = her_buffer()
    run(
        Collector(
            make_env(),
            RandomPolicy(make_env().action_spec),
            frames_per_batch=14,
            total_frames=280,
            replay_buffer=rb,
            trajs_per_batch=3,
        )
    )
    check_goals_from_own_future(rb)


def test_default_rollout_mode_is_refused_naming_the_mode_to_use():
    rb = her_buffer()
    run(Collector(make_env(), RandomPolicy(make_env().action_spec), frames_per_batch=14, total_frames=28, replay_buffer=rb))
    assert rb.storage._storage.batch_dims == 2  # [capacity, 7]: each env's slice is one item
    with pytest.raises(ValueError, match=r"multi-step items .*replay_write_mode=\"trajectory\""):
        rb.sample()


def test_trajs_per_batch_batches_written_by_hand():
    env = make_env()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # traj_format's default is changing
        collector = Collector(
            env, RandomPolicy(env.action_spec), frames_per_batch=14, total_frames=140, trajs_per_batch=4, traj_format="padded"
        )
        padded = next(iter(collector))
        collector.shutdown()
    assert (~padded["collector", "mask"]).any(), "the fixture should pad"
    rb = her_buffer()
    rb.extend(padded.reshape(-1))
    with pytest.raises(ValueError, match=r"padding.*traj_format=\"cat\""):
        rb.sample()
    rb = her_buffer()
    rb.extend(padded[padded["collector", "mask"]])  # the valid steps only
    check_goals_from_own_future(rb)

    collector = Collector(
        make_env(seed=1),
        RandomPolicy(env.action_spec),
        frames_per_batch=14,
        total_frames=140,
        trajs_per_batch=4,
        traj_format="cat",
    )
    rb = her_buffer()
    for batch in collector:
        rb.extend(batch)  # flat, whole trajectories
    collector.shutdown()
    check_goals_from_own_future(rb)


def test_flattened_rollout_of_variable_length_episodes_is_refused():
    # env.rollout of a batched env resets finished envs and goes on: each env's row ends
    # mid-episode unless it happens to end one; flattened, an episode runs into the next env's row
    env = make_env()
    data = env.rollout(30, RandomPolicy(env.action_spec), break_when_any_done=False)
    done = data["next", "done"].squeeze(-1)
    cut = (done[1] & ~done[0]).nonzero()  # steps where env 1 ends an episode and env 0 does not
    assert cut.numel(), "the fixture should have such a step"
    data = data[:, : int(cut[-1]) + 1]  # the flattened write then ends with a done row
    rb = her_buffer()
    rb.extend(data.reshape(-1))
    with pytest.raises(ValueError, match="without a done flag"):
        rb.sample()


def point_env():
    return make_env()


@pytest.mark.slow
def test_writer_processes_of_a_multi_sync_collector():
    # the workers write the shared buffer with their own copies of the sampler: the learner's
    # sampler sees none of those extend calls and rebuilds its layout from the stored rows
    from torchrl.collectors import MultiSyncCollector

    sampler = HERSampler(SparseGoalReward(0.4), strategy="final", k=1e9)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(2000), sampler=sampler, batch_size=2048, shared=True)
    collector = MultiSyncCollector(
        [point_env, point_env],
        RandomPolicy(make_env().action_spec),
        frames_per_batch=28,
        total_frames=168,
        replay_buffer=rb,
        replay_write_mode="trajectory",
    )
    run(collector)
    assert len(rb) > 0
    stored = rb.storage.get(torch.arange(len(rb)))
    ends = stored["next", "done"].reshape(-1).nonzero().squeeze(-1)
    batch = rb.sample()
    last = ends[torch.searchsorted(ends, batch["index"])]  # the last row of each sampled row's episode
    assert torch.equal(batch["desired_goal"], stored["next", "achieved_goal"][last])
