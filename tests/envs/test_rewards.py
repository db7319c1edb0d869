import pickle

import numpy as np
import pytest
import torch

from torchrl_demo.envs import FETCH_TASKS, SparseGoalReward, fetch_reward_fn


def test_sparse_reward_values_and_shapes():
    r = SparseGoalReward(0.05)
    ag = torch.zeros(4, 3)
    g = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0501, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert r(ag, g).tolist() == [0.0, 0.0, -1.0, -1.0]
    assert r(torch.zeros(2, 5, 3), torch.ones(2, 5, 3)).shape == (2, 5)
    assert r(torch.zeros(3), torch.zeros(3)).shape == ()
    assert torch.equal(r.success(ag, g), r(ag, g) + 1)


def test_sparse_reward_is_picklable_and_validates():
    r = pickle.loads(pickle.dumps(SparseGoalReward(0.07)))
    assert r.distance_threshold == 0.07
    with pytest.raises(ValueError, match="distance_threshold"):
        SparseGoalReward(0.0)
    with pytest.raises(ValueError, match="same shape"):
        SparseGoalReward()(torch.zeros(2, 3), torch.zeros(3, 3))


@pytest.mark.mujoco
@pytest.mark.parametrize("task", FETCH_TASKS)
def test_matches_compute_reward_on_random_batches(task):
    import gymnasium as gym

    fn = fetch_reward_fn(task)
    env = gym.make(task)
    rng = np.random.default_rng(0)
    for shape in [(1000,), (7, 11)]:
        ag = rng.normal(size=shape + (3,)) * 0.05
        g = ag + rng.normal(size=shape + (3,)) * 0.04  # about half within 5 cm
        expected = env.unwrapped.compute_reward(ag, g, {})
        got = fn(torch.as_tensor(ag), torch.as_tensor(g))
        assert got.shape == expected.shape
        np.testing.assert_array_equal(got.numpy(), expected.astype(np.float32))
        assert 0.1 < (expected == 0).mean() < 0.9
    env.close()
