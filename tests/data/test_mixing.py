"""DemoMixReplayBuffer: exact agent / demo counts per batch, the is_demo mask, one draw per buffer for many
batches, and entries only the agent rows carry (a collector's bookkeeping)."""

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.data.test_demos import demo_episodes
from tests.data.test_her import episodes as her_episodes
from torchrl_demo.data import DemoMixReplayBuffer, HERSampler, make_demo_buffer
from torchrl_demo.envs import SparseGoalReward


def buffers():
    agent = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=HERSampler(SparseGoalReward(0.05)), batch_size=64)
    agent.extend(her_episodes([10] * 5))
    demo_td = demo_episodes(n=3, T=10).exclude("observation", ("next", "observation"))
    demo_td.set("observation", torch.zeros(3, 10, 2))
    demo_td.set(("next", "observation"), torch.zeros(3, 10, 2))
    return agent, make_demo_buffer(demo_td, SparseGoalReward(0.05), batch_size=128)


def test_exact_counts_and_flags():
    agent, demos = buffers()
    batch = DemoMixReplayBuffer(agent, demos, batch_size=1024, demo_batch_size=128).sample()
    assert batch.shape == (1152,)
    assert (~batch["is_demo"][:1024]).all() and batch["is_demo"][1024:].all()
    assert (batch["achieved_goal"][1024:, 0] >= 100).all()  # demo episode ids start at 100
    assert (batch["achieved_goal"][:1024, 0] < 100).all()
    only_agent = DemoMixReplayBuffer(agent).sample()  # the agent buffer's own batch size, no demos
    assert only_agent.shape == (64,) and not only_agent["is_demo"].any()


def test_many_batches_in_one_draw_per_buffer():
    agent, demos = buffers()
    calls = {"agent": [], "demo": []}
    for name, buffer in (("agent", agent), ("demo", demos)):
        real = buffer.sample
        buffer.sample = lambda n, real=real, name=name: calls[name].append(n) or real(n)
    mix = DemoMixReplayBuffer(agent, demos, batch_size=32, demo_batch_size=16, keys=["observation", "action"])
    batches = mix.sample(4)
    assert calls == {"agent": [128], "demo": [64]}
    assert batches.shape == (4, 48) and mix.rows == 48
    assert set(batches.keys()) == {"observation", "action", "is_demo"}
    assert not batches["is_demo"][:, :32].any() and batches["is_demo"][:, 32:].all()


def test_extend_writes_the_agent_side_and_agent_only_entries_are_left_out():
    agent, demos = buffers()
    mix = DemoMixReplayBuffer(agent, demos, batch_size=32, demo_batch_size=16)
    before, demo_rows = len(mix), len(demos)
    extra = her_episodes([10] * 2)
    extra.set(("collector", "traj_ids"), torch.zeros(extra.shape[0], dtype=torch.int64))  # as a collector writes
    mix.extend(extra)
    assert len(mix) == before + 20 and len(demos) == demo_rows
    batch = mix.sample()
    assert ("collector", "traj_ids") not in batch.keys(True, True) and "index" not in batch.keys()
    with pytest.raises(KeyError, match=r"the demo rows lack the entries \[\('collector', 'traj_ids'\)\]"):
        mix.sample(keys=[("collector", "traj_ids")])


def test_bad_sizes_are_refused():
    agent, demos = buffers()
    with pytest.raises(ValueError, match="demo_batch_size=16 needs a demos buffer"):
        DemoMixReplayBuffer(agent, None, batch_size=32, demo_batch_size=16)
    with pytest.raises(ValueError, match="num_batches must be an int >= 1, got 0"):
        DemoMixReplayBuffer(agent, demos, batch_size=32, demo_batch_size=16).sample(0)
