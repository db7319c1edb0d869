"""HER semantics, on fixtures where every achieved goal encodes (episode, time).

Row t of episode e stores ag(s_t) = (e, t, 0) and next ag = ag(s_{t+1}) = (e, t + 1, 0), so a
relabelled goal tells exactly which state it came from.
"""

import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Transform

import torchrl_demo.data.her as her_module
from torchrl_demo.data import HERSampler, episode_bounds
from torchrl_demo.envs import SparseGoalReward

GOAL = 1000.0  # the original goal: far from every achieved goal


def episodes(lengths, first_id=0):
    """Flat, consecutive episodes with the given lengths."""
    rows = []
    for e, T in enumerate(lengths):
        t = torch.arange(T, dtype=torch.float32)
        eid = torch.full((T,), float(first_id + e))
        zero = torch.zeros(T)
        done = torch.zeros(T, 1, dtype=torch.bool)
        done[-1] = True
        rows.append(
            TensorDict(
                {
                    "observation": torch.stack([eid, t], -1),
                    "achieved_goal": torch.stack([eid, t, zero], -1),
                    "desired_goal": torch.full((T, 3), GOAL),
                    "action": torch.zeros(T, 2),
                    "next": {
                        "observation": torch.stack([eid, t + 1], -1),
                        "achieved_goal": torch.stack([eid, t + 1, zero], -1),
                        "desired_goal": torch.full((T, 3), GOAL),
                        "reward": -torch.ones(T, 1),
                        "done": done,
                        "truncated": done.clone(),
                        "terminated": torch.zeros(T, 1, dtype=torch.bool),
                    },
                },
                batch_size=[T],
            )
        )
    return torch.cat(rows)


def make_rb(capacity=10_000, storage_cls=LazyTensorStorage, batch_size=4096, **kw):
    sampler = HERSampler(SparseGoalReward(0.05), **kw)
    return TensorDictReplayBuffer(storage=storage_cls(capacity), sampler=sampler, batch_size=batch_size), sampler


def episode_length_of(batch, lengths_by_id):
    return torch.tensor([lengths_by_id[int(e)] for e in batch["observation"][:, 0]])


def check_future(batch, lengths_by_id):
    """Every relabelled goal comes from the same episode, at a state t+1..T."""
    m = batch["her_relabelled"]
    g, obs = batch["desired_goal"][m], batch["observation"][m]
    T = episode_length_of(batch, lengths_by_id)[m]
    assert torch.equal(g[:, 0], obs[:, 0]), "relabelled goal from another episode"
    assert (g[:, 1] >= obs[:, 1] + 1).all(), "goal from s_t or earlier (must be s_{t+1}..s_T)"
    assert (g[:, 1] <= T.float()).all(), "goal beyond the episode's final state"
    assert (batch["desired_goal"][~m] == GOAL).all(), "non-relabelled rows must keep their goal"


def test_episode_bounds():
    done = torch.tensor([0, 0, 1, 1, 0, 1], dtype=torch.bool)
    to_end, from_start = episode_bounds(done)
    assert to_end.tolist() == [2, 1, 0, 0, 1, 0]
    assert from_start.tolist() == [0, 1, 2, 0, 0, 1]


def test_future_goals_rewards_and_keys():
    rb, _ = make_rb()
    rb.extend(episodes([50] * 20))
    batch = rb.sample()
    check_future(batch, {e: 50 for e in range(20)})
    # rewards recomputed for every row with the relabelled goal: r_t = r(ag(s_{t+1}), g)
    expected = SparseGoalReward(0.05)(batch["next", "achieved_goal"], batch["desired_goal"]).unsqueeze(-1)
    assert torch.equal(batch["next", "reward"], expected)
    assert torch.equal(batch["next", "desired_goal"], batch["desired_goal"])
    # the relabel whose goal is ag(s_{t+1}) itself gets reward 0: those exist and are the only zeros
    m = batch["her_relabelled"]
    zero = batch["next", "reward"].squeeze(-1) == 0
    assert zero.any()
    assert torch.equal(zero, m & (batch["desired_goal"][:, 1] == batch["observation"][:, 1] + 1))


def test_relabel_probability_follows_k():
    for k, p in [(4, 0.8), (1, 0.5), (0, 0.0)]:
        rb, _ = make_rb(k=k, batch_size=20_000)
        rb.extend(episodes([10] * 10))
        frac = rb.sample()["her_relabelled"].float().mean().item()
        assert abs(frac - p) < 0.02, (k, frac)


def test_future_is_uniform_over_next_to_final_state():
    # t=0 of a T=4 episode: goals ag(s_1)..ag(s_4), each with probability 1/4; s_T = s_4 included.
    rb, _ = make_rb(k=1e9, batch_size=40_000)
    rb.extend(episodes([4]))
    batch = rb.sample()
    first = batch["observation"][:, 1] == 0
    counts = torch.bincount(batch["desired_goal"][first, 1].long(), minlength=5)
    assert counts[0] == 0
    share = counts[1:].float() / counts[1:].sum()
    assert torch.allclose(share, torch.full((4,), 0.25), atol=0.03), share
    # the final state's achieved goal (t=4) is used: torchrl 0.15's HERReplayBuffer never does
    assert counts[4] > 0


def test_final_and_episode_strategies():
    rb, _ = make_rb(strategy="final", k=1e9)
    rb.extend(episodes([7, 3]))
    b = rb.sample()
    T = episode_length_of(b, {0: 7, 1: 3})
    assert torch.equal(b["desired_goal"][:, 1], T.float())
    rb, _ = make_rb(strategy="episode", k=1e9)
    rb.extend(episodes([7, 3]))
    b = rb.sample()
    T = episode_length_of(b, {0: 7, 1: 3})
    g = b["desired_goal"]
    assert torch.equal(g[:, 0], b["observation"][:, 0])
    assert (g[:, 1] >= 1).all() and (g[:, 1] <= T).all()
    assert (g[:, 1] < b["observation"][:, 1] + 1).any(), "episode strategy must also use past states"


def test_full_rolling_buffer_keeps_being_written():
    # capacity not a multiple of the episode length: episodes wrap around the storage end and
    # the oldest episode loses its first rows. torchrl 0.15's HERReplayBuffer crashes here.
    rb, sampler = make_rb(capacity=125, batch_size=2048)
    lengths = {}
    next_id = 0
    for step in range(40):
        n = 1 + step % 3
        rb.extend(episodes([10] * n, first_id=next_id))
        lengths.update({next_id + i: 10 for i in range(n)})
        next_id += n
        batch = rb.sample()
        check_future(batch, lengths)
    assert len(rb) == 125
    # rows whose episode head was overwritten still relabel within their surviving tail
    rb2, _ = make_rb(capacity=125, strategy="episode", k=1e9, batch_size=4096)
    for step in range(13):
        rb2.extend(episodes([10], first_id=step))
    b = rb2.sample()
    assert torch.equal(b["desired_goal"][:, 0], b["observation"][:, 0])


def test_many_writes_between_samples_overwrite_pending_rows():
    # writes that wrap the storage several times before the next sample: only surviving rows count
    rb, _ = make_rb(capacity=64)
    for i in range(23):
        rb.extend(episodes([3 + i % 7], first_id=i))
    check_future(rb.sample(), {i: 3 + i % 7 for i in range(23)})


def test_writes_of_different_sizes_and_lengths():
    # torchrl 0.15's HERReplayBuffer crashes when successive extend calls differ in size
    rb, _ = make_rb(capacity=1000)
    lengths = {}
    next_id = 0
    for sizes in ([5, 9], [50], [3, 3, 3, 1], [17]):
        rb.extend(episodes(sizes, first_id=next_id))
        lengths.update({next_id + i: T for i, T in enumerate(sizes)})
        next_id += len(sizes)
        check_future(rb.sample(), lengths)


def test_several_envs_flattened():
    # td[n_envs, T] from a batched env -> reshape(-1) gives consecutive whole episodes
    data = torch.stack([episodes([8], first_id=i) for i in range(3)])  # [3, 8]
    rb, _ = make_rb()
    rb.extend(data.reshape(-1))
    check_future(rb.sample(), {0: 8, 1: 8, 2: 8})


def test_relabelling_happens_before_buffer_transforms():
    seen = {}

    class Record(Transform):
        def forward(self, td):
            seen["goal"] = td["desired_goal"].clone()
            seen["reward"] = td["next", "reward"].clone()
            return td

    rb, _ = make_rb()
    rb.append_transform(Record())
    rb.extend(episodes([20] * 5))
    batch = rb.sample()
    assert torch.equal(seen["goal"], batch["desired_goal"])
    assert torch.equal(seen["reward"], batch["next", "reward"])
    assert batch["her_relabelled"].any()


def test_plain_replay_buffer_and_memmap_storage(tmp_path):
    sampler = HERSampler(SparseGoalReward(0.05))
    rb = ReplayBuffer(storage=LazyMemmapStorage(500, scratch_dir=tmp_path), sampler=sampler, batch_size=1024)
    rb.extend(episodes([25] * 4))
    batch = rb.sample()
    check_future(batch, {e: 25 for e in range(4)})


def test_write_not_ending_an_episode_is_an_error():
    rb, _ = make_rb()
    data = episodes([10])[:7]  # an episode cut in the middle
    rb.extend(data)
    with pytest.raises(ValueError, match=r"storage indices 0\.\.6 does not end an episode"):
        rb.sample()


def test_layout_cost_is_per_written_row(monkeypatch):
    # the sampler reads each written row's done flag once, never the whole storage
    reads = []
    real = her_module._read

    def counting(storage, key, index):
        if key == ("next", "done"):
            reads.append(int(index.numel()) if isinstance(index, torch.Tensor) else index.stop - index.start)
        return real(storage, key, index)

    monkeypatch.setattr(her_module, "_read", counting)
    rb, _ = make_rb(capacity=100_000, batch_size=256)
    for i in range(20):
        rb.extend(episodes([50], first_id=i))
        rb.sample()
    assert reads == [50] * 20


def test_state_dict_and_dumps_loads_round_trip(tmp_path):
    rb, sampler = make_rb(capacity=64, batch_size=512)
    for i in range(10):
        rb.extend(episodes([10], first_id=i))
    rb.sample()
    rb.extend(episodes([5], first_id=10))  # pending write, not yet read
    state = sampler.state_dict()

    fresh = HERSampler(SparseGoalReward(0.05))
    fresh.load_state_dict(state)
    assert torch.equal(fresh._index.to_end, sampler._index.to_end)
    assert [p.tolist() for p in fresh._index.pending] == [p.tolist() for p in sampler._index.pending]

    rb.dumps(tmp_path / "rb")
    rb2, _ = make_rb(capacity=64, batch_size=512)
    rb2.loads(tmp_path / "rb")
    torch.manual_seed(3)
    a = rb.sample()
    torch.manual_seed(3)
    b = rb2.sample()
    assert torch.equal(a["desired_goal"], b["desired_goal"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])

    with pytest.raises(ValueError, match="strategy"):
        HERSampler(SparseGoalReward(0.05), strategy="final").load_state_dict(state)


def test_sampler_pickles():
    _, sampler = make_rb()
    clone = pickle.loads(pickle.dumps(sampler))
    assert clone.relabel_prob == sampler.relabel_prob and clone.strategy == "future"


def test_sample_episodes_matches_buffer_semantics():
    sampler = HERSampler(SparseGoalReward(0.05))
    batch = sampler.sample_episodes(episodes([6, 9]), 4096)
    check_future(batch, {0: 6, 1: 9})


def test_bad_arguments():
    with pytest.raises(ValueError, match="strategy"):
        HERSampler(SparseGoalReward(), strategy="futur")
    with pytest.raises(ValueError, match="k must be"):
        HERSampler(SparseGoalReward(), k=-1)
    with pytest.raises(TypeError, match="callable"):
        HERSampler(0.05)


def test_replay_buffer_ensemble_does_not_silently_skip_relabelling():
    # torchrl's ReplayBufferEnsemble bypasses relabelling hooks: ours refuses to go on silently
    from torchrl.data import ReplayBufferEnsemble

    rb1, _ = make_rb(batch_size=64)
    rb2, _ = make_rb(batch_size=64)
    rb1.extend(episodes([10] * 3))
    rb2.extend(episodes([10] * 3, first_id=3))
    ensemble = ReplayBufferEnsemble(rb1, rb2, batch_size=128, sample_from_all=True)
    with pytest.raises(RuntimeError, match="previous batch was not relabelled"):
        for _ in range(3):
            ensemble.sample()


def test_packed_storage_holds_the_same_data_and_works_with_her(tmp_path):
    from torchrl_demo.data import PackedTensorStorage

    data = episodes([10] * 5)
    rb, _ = make_rb(capacity=64, storage_cls=PackedTensorStorage, batch_size=2048)
    rb.extend(data)
    stored = rb.storage.get(torch.arange(50))
    assert (stored.exclude("index") == data).all()
    obs = rb.storage._storage.get("observation")
    assert not obs.is_contiguous() and obs.stride(0) > obs.shape[1]  # a column slice of a packed buffer
    for i in range(5, 12):  # keeps working when full and wrapped
        rb.extend(episodes([10], first_id=i))
        check_future(rb.sample(), {e: 10 for e in range(12)})
    rb.dumps(tmp_path / "rb")
    rb2, _ = make_rb(capacity=64, storage_cls=PackedTensorStorage, batch_size=2048)
    rb2.loads(tmp_path / "rb")
    assert (rb2.storage.get(torch.arange(64)) == rb.storage.get(torch.arange(64))).all()


# ---------------------------------------------------------------- reward_fn forms
def test_torchrl_style_reward_fn_of_a_tensordict_gives_the_same_rewards():
    reward = SparseGoalReward(0.05)
    seen = {}

    def reward_of_td(td):  # torchrl.data.HERReplayBuffer's form: the relabelled batch in, reward out
        seen["goal"] = td["desired_goal"].clone()
        return reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1)

    batches = []
    for fn in (reward, reward_of_td):
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(200),
            sampler=HERSampler(fn),
            batch_size=2048,
            generator=torch.Generator().manual_seed(0),
        )
        rb.extend(episodes([10] * 5))
        batches.append(rb.sample())
    a, b = batches
    assert torch.equal(a["desired_goal"], b["desired_goal"]) and torch.equal(a["her_relabelled"], b["her_relabelled"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert (a["next", "reward"] == 0).any() and (a["next", "reward"] == -1).any()
    assert torch.equal(seen["goal"], b["desired_goal"]), "reward_fn(td) must see the relabelled goals"


def test_reward_input_is_explicit_where_the_signature_does_not_tell():
    reward = SparseGoalReward(0.05)

    class TDReward(torch.nn.Module):  # nn.Module.__call__ takes (*args, **kwargs)
        def forward(self, td):
            return reward(td["next", "achieved_goal"], td["desired_goal"])

    with pytest.raises(TypeError, match="reward_input"):
        HERSampler(TDReward())
    sampler = HERSampler(TDReward(), reward_input="tensordict")
    out = sampler.sample_episodes(episodes([6, 9]), 512)
    assert torch.equal(out["next", "reward"].squeeze(-1), reward(out["next", "achieved_goal"], out["desired_goal"]))
    with pytest.raises(ValueError, match="reward_input"):
        HERSampler(reward, reward_input="td")
    assert HERSampler(lambda ag, g: reward(ag, g)).reward_input == "goals"
    assert HERSampler(lambda td: reward(td["next", "achieved_goal"], td["desired_goal"])).reward_input == "tensordict"


def _expected_return(t: int, T: int, goal_step: int | None, gamma: float) -> float:
    """G_t of a row at step t of an episode of T steps whose goal is reached at exactly one next state,
    s_{goal_step} (None: never): reward 0 at k = goal_step - 1, -1 elsewhere, the last reward repeated."""
    rewards = [0.0 if goal_step is not None and k + 1 == goal_step else -1.0 for k in range(t, T)]
    return sum(gamma**i * r for i, r in enumerate(rewards)) + gamma ** (T - t) * rewards[-1] / (1 - gamma)


@pytest.mark.parametrize("capacity", [10_000, 10])  # 10: the last episode wraps around the ring
def test_returns_follow_each_rows_relabelled_goal_to_its_episodes_end(capacity):
    gamma = 0.9
    rb, sampler = make_rb(capacity=capacity, batch_size=2000, return_gamma=gamma)
    lengths = {0: 4, 1: 4, 2: 4}
    for e in range(3):
        rb.extend(episodes([4], first_id=e))
    batch = rb.sample()
    assert batch["return_to_go"].shape == (2000, 1)
    t, goal = batch["observation"][:, 1].long(), batch["desired_goal"]
    relabelled = batch["her_relabelled"]
    for i in range(2000):
        T = lengths[int(batch["observation"][i, 0])]
        step = int(goal[i, 1]) if relabelled[i] else None
        assert float(batch["return_to_go"][i]) == pytest.approx(_expected_return(int(t[i]), T, step, gamma), abs=1e-5)
    assert relabelled.any() and (~relabelled).any()
    # rows that keep the unreachable goal cost -1 at every step, forever
    assert torch.allclose(batch["return_to_go"][~relabelled], torch.tensor(-1 / (1 - gamma)))
    with pytest.raises(ValueError, match="return_gamma must be in"):
        HERSampler(SparseGoalReward(0.05), return_gamma=1.0)
