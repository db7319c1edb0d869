import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_demo.modules import GoalExploration, RunningNormalizer, make_actor_critic


def test_normalizer_matches_numpy_and_clips():
    norm = RunningNormalizer(3, eps=0.01, clip=5.0)
    rng = np.random.default_rng(0)
    a, b = rng.normal(2.0, 3.0, size=(100, 3)), rng.normal(-1.0, 0.5, size=(50, 3))
    norm.update(torch.as_tensor(a, dtype=torch.float32))
    norm.update(torch.as_tensor(b, dtype=torch.float32))
    x = np.concatenate([a, b])
    np.testing.assert_allclose(norm.mean.numpy(), x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.std.numpy(), x.std(0), rtol=1e-4)
    out = norm(torch.tensor([[1e6, -1e6, 2.0]]))
    assert out[0, 0] == 5.0 and out[0, 1] == -5.0


def test_normalizer_std_floor_and_state_dict():
    norm = RunningNormalizer(2, eps=0.01)
    norm.update(torch.ones(10, 2))
    assert torch.allclose(norm.std, torch.full((2,), 0.01))
    fresh = RunningNormalizer(2)
    fresh.load_state_dict(norm.state_dict())
    assert torch.equal(fresh.mean, norm.mean) and int(fresh.count) == 10
    with pytest.raises(ValueError, match="last dim 2"):
        norm.update(torch.ones(3, 4))


def test_actor_critic_share_normalizers_and_respect_bounds():
    low, high = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 0.0])
    policy, actor, critic = make_actor_critic(4, 3, low, high, hidden=(16, 16))
    assert actor.obs_norm is critic.obs_norm and actor.goal_norm is critic.goal_norm
    td = TensorDict({"observation": torch.randn(64, 4) * 100, "desired_goal": torch.randn(64, 3)}, [64])
    action = policy(td)["action"]
    assert action.shape == (64, 2)
    assert (action >= low).all() and (action <= high).all()
    assert critic(td["observation"], td["desired_goal"], action).shape == (64, 1)
    target = actor.target_copy()
    assert target.obs_norm is actor.obs_norm and target.net is not actor.net
    assert all(not p.requires_grad for p in target.parameters())
    # normaliser statistics are saved with the actor
    assert "obs_norm.mean" in actor.state_dict()


@pytest.mark.parametrize("noise,scale", [("gaussian", 0.2), ("uniform", 0.1)])
def test_exploration_bounds_and_magnitude(noise, scale):
    low, high = -torch.ones(4) * 2, torch.ones(4) * 2
    exp = GoalExploration(low, high, noise=noise, noise_scale=scale, random_eps=0.0)
    base = torch.zeros(20_000, 4)
    out = exp(TensorDict({"action": base.clone()}, [20_000]))["action"]
    noise_vals = out - base
    if noise == "uniform":
        assert noise_vals.abs().max() <= scale * 2 + 1e-6  # max_u = 2
        assert noise_vals.abs().max() > 0.9 * scale * 2
    else:
        assert abs(noise_vals.std().item() - scale * 2) < 0.02
    edge = exp(TensorDict({"action": torch.full((1000, 4), 2.0)}, [1000]))["action"]
    assert (edge <= 2.0).all() and (edge >= -2.0).all()


def test_random_actions_and_deterministic_mode():
    low, high = torch.zeros(3), torch.ones(3)
    exp = GoalExploration(low, high, noise="uniform", noise_scale=0.0, random_eps=0.3)
    base = torch.full((20_000, 3), 0.5)
    out = exp(TensorDict({"action": base.clone()}, [20_000]))["action"]
    changed = (out != base).any(-1).float().mean().item()
    assert abs(changed - 0.3) < 0.02
    assert out.min() >= 0 and out.max() <= 1
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        same = exp(TensorDict({"action": base.clone()}, [20_000]))["action"]
    assert torch.equal(same, base)
    with pytest.raises(ValueError, match="random_eps"):
        GoalExploration(low, high, random_eps=1.5)
    with pytest.raises(ValueError, match="noise must be"):
        GoalExploration(low, high, noise="ou")


def test_random_actions_anneal_with_env_steps_and_travel_with_the_weights():
    from tensordict import TensorDict as TD
    from tensordict.nn import TensorDictSequential

    low, high = torch.zeros(3), torch.ones(3)
    exp = GoalExploration(
        low,
        high,
        noise="uniform",
        noise_scale=0.0,
        random_eps=0.3,
        random_eps_end=0.1,
        annealing_num_steps=1000,
        generator=torch.Generator().manual_seed(0),
    )
    base = torch.full((20_000, 3), 0.5)

    def share_random():
        return (exp(TD({"action": base.clone()}, [20_000]))["action"] != base).any(-1).float().mean().item()

    assert exp.random_eps == pytest.approx(0.3) and abs(share_random() - 0.3) < 0.02
    exp.step(500)  # halfway
    assert exp.random_eps == pytest.approx(0.2) and abs(share_random() - 0.2) < 0.02
    exp.step(400), exp.step(5000)  # past the end: it stays there
    assert exp.random_eps == pytest.approx(0.1) and abs(share_random() - 0.1) < 0.02
    # the current value is a buffer of the exploring policy: what a collector's weight sync sends
    sent = TD.from_module(TensorDictSequential(exp))
    assert float(sent.get(("module", "0", "eps"))) == pytest.approx(0.1)

    constant = GoalExploration(low, high, random_eps=0.3)
    constant.step(10_000)
    assert constant.random_eps == pytest.approx(0.3)
    with pytest.raises(ValueError, match="annealing_num_steps >= 1"):
        GoalExploration(low, high, random_eps=0.3, random_eps_end=0.0)
