"""HERSampler on every way rows reach the storage.

Fixtures from ``test_her``: row t of episode e stores ag(s_t) = (e, t, 0) and next ag =
(e, t + 1, 0). With ``strategy="final"`` and ``k`` huge, every goal must be ag(s_T) = (e, T, 0)
of the row's own episode, so a layout that is wrong in any row shows in the sampled goals.
"""

import multiprocessing
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from tests.data.test_her import GOAL, check_future, episode_length_of, episodes, make_rb
from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.data.her import _EpisodeIndex
from torchrl_demo.envs import SparseGoalReward


def final_rb(storage, batch_size=4096):
    sampler = HERSampler(SparseGoalReward(0.05), strategy="final", k=1e9)
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size), sampler


def assert_final_goals(batch, lengths_by_id):
    """Every goal is ag(s_T) of the row's own episode (strategy 'final', always relabelled)."""
    T = episode_length_of(batch, lengths_by_id)
    assert batch["her_relabelled"].all()
    assert torch.equal(batch["desired_goal"][:, 0], batch["observation"][:, 0]), "goal from another episode"
    assert torch.equal(batch["desired_goal"][:, 1], T.float()), "goal is not the episode's final state"


def with_traj_ids(td, ids):
    td.set(("collector", "traj_ids"), torch.as_tensor(ids, dtype=torch.long))
    return td


def padded(lengths, first_id=0):
    """What ``Collector(trajs_per_batch=k, traj_format="padded")`` yields, flattened: each
    trajectory zero-padded to the longest, with ("collector", "mask") and traj ids (0 in padding)."""
    T = max(lengths)
    rows = []
    for i, n in enumerate(lengths):
        ep = with_traj_ids(episodes([n], first_id=first_id + i), [first_id + i] * n)
        ep.set(("collector", "mask"), torch.ones(n, dtype=torch.bool))
        pad = ep[:1].clone().zero_().expand(T - n).clone()
        rows.append(torch.cat([ep, pad]) if T > n else ep)
    return torch.cat(rows)


# ---------------------------------------------------------------- item 1: boundaries in a write
def test_episode_cut_short_inside_a_write_is_refused():
    # env 0's segment ends mid-episode (no done), env 1's ends its episode: flattened, the last
    # row is done, but rows 0..5 would take goals from episode 1.
    data = torch.cat([episodes([10])[:6], episodes([10], first_id=1)])
    rb, _ = make_rb()
    rb.extend(data)
    with pytest.raises(ValueError, match=r"storage rows 5 and 6 .*without a done flag") as err:
        rb.sample()
    assert "achieved_goal" in str(err.value)
    # refused for good, not only once: the bad rows are still in the storage
    with pytest.raises(ValueError, match="without a done flag"):
        rb.sample()


def test_padded_trajectories_are_refused_with_the_fix():
    # the longest trajectory last: the write's last row is done, padding sits inside the write
    rb, _ = make_rb()
    rb.extend(padded([7, 4, 10]))
    with pytest.raises(ValueError, match=r"traj_ids.*padding.*traj_format=\"cat\""):
        rb.sample()


def test_valid_steps_of_padded_trajectories_are_accepted():
    data = padded([7, 4, 10])
    rb, _ = make_rb()
    rb.extend(data[data["collector", "mask"]])
    check_future(rb.sample(), {0: 7, 1: 4, 2: 10})


def test_traj_ids_mark_boundaries_even_where_goals_look_continuous():
    # one continuous chain of 10 states, but the collector says these are two trajectories
    data = with_traj_ids(episodes([10]), [4] * 5 + [5] * 5)
    rb, _ = make_rb()
    rb.extend(data)
    with pytest.raises(ValueError, match=r"traj_ids.* 4 to 5 between storage rows 4 and 5"):
        rb.sample()
    # the same ids with a done at the change are fine
    data = with_traj_ids(episodes([5, 5]), [4] * 5 + [5] * 5)
    rb, _ = make_rb()
    rb.extend(data)
    check_future(rb.sample(), {0: 5, 1: 5})


def test_sample_episodes_checks_every_row_too():
    sampler = HERSampler(SparseGoalReward(0.05))
    with pytest.raises(ValueError, match="without a done flag"):
        sampler.sample_episodes(torch.cat([episodes([10])[:6], episodes([10], first_id=1)]), 64)


# ---------------------------------------------------------------- item 2: writes the sampler did not see
def test_storage_set_directly():
    rb, _ = final_rb(LazyTensorStorage(200))
    rb.extend(episodes([5] * 4))
    assert_final_goals(rb.sample(), {e: 5 for e in range(4)})
    # rows 20..59 written behind the buffer's back: three new episodes
    rb.storage.set(torch.arange(20, 50), episodes([10, 20], first_id=4))
    assert_final_goals(rb.sample(), {0: 5, 1: 5, 2: 5, 3: 5, 4: 10, 5: 20})
    # and overwriting existing rows in place (storage[...] = ..., no cursor update)
    rb.storage[torch.arange(0, 20)] = episodes([20], first_id=6)
    assert_final_goals(rb.sample(), {4: 10, 5: 20, 6: 20})


def test_second_buffer_over_the_same_storage():
    # e.g. a collector's buffer writes, the HER buffer over the same storage samples. (Two
    # buffers that both write start from their own writer cursors; torchrl 0.15 then counts the
    # storage's length per write, not per row, so rows nobody wrote become part of it.)
    storage = LazyTensorStorage(100)
    writer = TensorDictReplayBuffer(storage=storage)
    rb, _ = final_rb(storage)
    writer.extend(episodes([5] * 6))
    assert_final_goals(rb.sample(), {e: 5 for e in range(6)})
    writer.extend(episodes([10, 10], first_id=6))
    assert_final_goals(rb.sample(), {**{e: 5 for e in range(6)}, 6: 10, 7: 10})
    for i in range(8, 16):  # until the storage is full and wraps
        writer.extend(episodes([9], first_id=i))
    assert len(storage) == 100
    lengths = {**{e: 5 for e in range(6)}, 6: 10, 7: 10, **{e: 9 for e in range(8, 16)}}
    assert_final_goals(rb.sample(), lengths)


def test_storage_filled_before_the_buffer_exists():
    storage = LazyTensorStorage(100)
    storage.set(torch.arange(0, 40), episodes([10, 30]))
    rb, _ = final_rb(storage)
    assert_final_goals(rb.sample(), {0: 10, 1: 30})
    # (the new buffer's writer starts at row 0, torchrl's round-robin writer does not resume at the
    # storage's length: its next write overwrites rows 0.., a TorchRL matter, not HER's)


def test_storage_loaded_from_disk(tmp_path):
    src, _ = final_rb(LazyMemmapStorage(64, scratch_dir=tmp_path / "a"))
    for i in range(9):  # wraps: the storage is full, the oldest episode lost its first rows
        src.extend(episodes([10], first_id=i))
    src.storage.dumps(tmp_path / "storage")
    rb, _ = final_rb(LazyMemmapStorage(64, scratch_dir=tmp_path / "b"))
    rb.storage.loads(tmp_path / "storage")  # only the storage: the sampler never saw a write
    assert_final_goals(rb.sample(), {e: 10 for e in range(9)})
    b = make_rb(capacity=64)[0]
    b.storage.loads(tmp_path / "storage")
    check_future(b.sample(), {e: 10 for e in range(9)})


def _child_writes(rb, first_id):
    rb.extend(episodes([10, 10], first_id=first_id))
    os._exit(0)


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs fork")
def test_writer_process(tmp_path):
    # a writer process (as a multi-process collector's workers) extends the shared storage with
    # its own copy of the buffer: this process's sampler never sees those extend calls
    rb, _ = final_rb(LazyMemmapStorage(200, scratch_dir=tmp_path))
    rb.extend(episodes([5, 5]))  # initialises the memory-mapped storage in this process
    assert_final_goals(rb.sample(), {0: 5, 1: 5})
    child = multiprocessing.get_context("fork").Process(target=_child_writes, args=(rb, 2))
    child.start()
    child.join(60)
    assert child.exitcode == 0
    assert len(rb) == 30
    assert_final_goals(rb.sample(), {0: 5, 1: 5, 2: 10, 3: 10})


def test_empty_then_write_again():
    rb, _ = final_rb(LazyTensorStorage(100))
    rb.extend(episodes([10] * 3))
    rb.sample()
    rb.empty()
    rb.extend(episodes([4, 6], first_id=3))
    assert len(rb) == 10
    assert_final_goals(rb.sample(), {3: 4, 4: 6})


def test_rebuilt_layout_equals_the_incremental_one():
    # the rebuild (after an unseen write) must agree with the incremental layout on every row,
    # including episodes that wrap around the storage end and the oldest one's surviving tail
    gen = torch.Generator().manual_seed(0)
    for capacity in (37, 64, 100):
        rb, sampler = make_rb(capacity=capacity, strategy="episode", batch_size=16)
        next_id = 0
        for _ in range(25):
            lengths = torch.randint(1, 12, (int(torch.randint(1, 4, (1,), generator=gen)),), generator=gen).tolist()
            rb.extend(episodes(lengths, first_id=next_id))
            next_id += len(lengths)
            rb.sample()
            incremental = sampler._index.to_end.clone(), sampler._index.from_start.clone()
            row = torch.arange(1)
            rb.storage.set(row, rb.storage.get(row), set_cursor=False)  # an unseen (identical) write
            rb.sample()  # rebuilds the layout from the stored rows
            assert torch.equal(sampler._index.to_end, incremental[0]), capacity
            assert torch.equal(sampler._index.from_start, incremental[1]), capacity


def test_state_without_the_watermark_still_loads():
    # state saved before the watermark existed: it loads, and the layout is rebuilt from storage
    rb, sampler = make_rb(capacity=64, strategy="final", k=1e9)
    for i in range(8):
        rb.extend(episodes([10], first_id=i))
    rb.sample()
    state = {k: v for k, v in sampler.state_dict().items() if k in ("strategy", "k", "to_end", "from_start", "pending")}
    sampler.load_state_dict(state)
    rb.extend(episodes([3], first_id=8))
    b = rb.sample()
    assert_final_goals(b, {**{e: 10 for e in range(8)}, 8: 3})
    assert (b["desired_goal"] != GOAL).all()


def test_unseen_write_that_breaks_the_contract_is_an_error():
    rb, _ = make_rb()
    rb.extend(episodes([10] * 2))
    rb.sample()
    rb.storage.set(torch.arange(20, 27), episodes([10], first_id=2)[:7])  # no done at row 26
    with pytest.raises(ValueError, match="storage row 26 .*does not end an episode"):
        rb.sample()


def test_layout_follows_rows_of_mixed_origin():
    # written by the buffer, overwritten in place behind its back, then the buffer again
    rb, _ = final_rb(LazyTensorStorage(60))
    rb.extend(episodes([10, 10]))  # rows 0..19
    rb.storage[torch.arange(0, 10)] = episodes([4, 6], first_id=2)  # set_cursor=False: length unchanged
    rb.extend(episodes([20], first_id=4))  # rows 20..39
    assert_final_goals(rb.sample(), {1: 10, 2: 4, 3: 6, 4: 20})


def test_storage_data_is_unchanged_by_the_checks():
    data = episodes([6, 9])
    rb, _ = make_rb(capacity=20)
    rb.extend(data)
    rb.sample()
    assert (rb.storage.get(torch.arange(15)).exclude("index") == data).all()
    assert isinstance(rb.storage._storage, TensorDict)


@pytest.mark.parametrize("buffer_cls", [TensorDictReplayBuffer, ReplayBuffer])
@pytest.mark.parametrize("storage", ["lazy", "memmap", "packed"])
def test_the_buffers_own_writes_never_rebuild(monkeypatch, tmp_path, buffer_cls, storage):
    # the watermark must account for every write of the buffer itself (extend, add, empty
    # writes), or each sample after a write would pay a pass over the storage
    rebuilds = []
    real = _EpisodeIndex.rebuild
    monkeypatch.setattr(_EpisodeIndex, "rebuild", lambda self, s: (rebuilds.append(len(s)), real(self, s)))
    make = {
        "lazy": lambda: LazyTensorStorage(50),
        "memmap": lambda: LazyMemmapStorage(50, scratch_dir=tmp_path),
        "packed": lambda: PackedTensorStorage(50),
    }[storage]
    rb = buffer_cls(storage=make(), sampler=HERSampler(SparseGoalReward(0.05)), batch_size=64)
    for i in range(12):  # wraps twice
        rb.extend(episodes([3 + i % 4], first_id=i))
        if i % 3 == 0:
            rb.add(episodes([1], first_id=100 + i)[0])
            if buffer_cls is TensorDictReplayBuffer:  # ReplayBuffer refuses empty writes
                rb.extend(episodes([1], first_id=200 + i)[:0])
        rb.sample()
    assert rebuilds == []
    rb.storage.set(torch.arange(1), rb.storage.get(torch.arange(1)), set_cursor=False)
    rb.sample()
    assert rebuilds == [50]
