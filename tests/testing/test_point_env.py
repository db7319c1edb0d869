import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_demo.data.demos import load_demo_set, make_demo_buffer, save_demo_set
from torchrl_demo.testing import PointGoalDemonstrator, PointGoalEnv, collect_point_demos


def test_specs_and_time_indices():
    env = PointGoalEnv(num_envs=3, max_steps=4)
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(4, break_when_any_done=False)
    # the step's reward and success are those of the state the action led to: r_t = r(ag_{t+1}, g)
    expected = env.reward_fn(td["next", "achieved_goal"], td["desired_goal"])
    assert torch.equal(td["next", "reward"].squeeze(-1), expected)
    assert torch.equal(td["next", "is_success"], expected + 1)
    assert torch.equal(td["next", "observation"][..., :2], td["next", "achieved_goal"])
    assert torch.equal(td["next", "observation"][..., -1], torch.arange(1, 5).float().expand(3, 4) / 4)
    # truncated (never terminated) at max_steps only
    assert td["next", "truncated"].squeeze(-1)[:, -1].all() and not td["next", "truncated"][:, :-1].any()
    assert not td["next", "terminated"].any()


def test_actions_carry_no_gradient_into_the_env():
    env = PointGoalEnv(num_envs=2)
    td = env.reset()
    td["action"] = torch.zeros(2, 2, requires_grad=True) * 1.0
    out = env.step(td)
    assert not out["next", "observation"].requires_grad


def test_demonstrator_reaches_every_goal_and_is_seeded():
    def demos(seed, noise_scale=0.0):
        env = PointGoalEnv(num_envs=30, dim=3, max_steps=10, step_size=0.2, threshold=0.05)
        return collect_point_demos(env, seed=seed, noise_scale=noise_scale)

    exact = demos(5)
    assert exact.shape == (30, 10)
    assert (exact["next", "is_success"][:, -1] == 1).all()  # 10 steps of 0.2 reach any goal in [-1, 1]^3
    assert torch.equal(exact["action"], demos(5)["action"])
    assert not torch.equal(exact["desired_goal"], demos(6)["desired_goal"])
    noisy = demos(5, noise_scale=0.5)
    assert torch.equal(noisy["action"], demos(5, noise_scale=0.5)["action"])  # its noise is seeded too
    assert not torch.equal(noisy["action"], exact["action"])


def test_demonstrator_action():
    expert = PointGoalDemonstrator(0.25)
    td = TensorDict(
        {
            "achieved_goal": torch.tensor([[0.0, 0.0], [0.5, -0.5]]),
            "desired_goal": torch.tensor([[0.1, -1.0], [0.5, -0.5]]),
        },
        [2],
    )
    # the distance in steps, clipped to the action bounds; zero on the goal
    assert torch.allclose(expert(td)["action"], torch.tensor([[0.4, -1.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="step_size"):
        PointGoalDemonstrator(0.0)
    with pytest.raises(ValueError, match="noise_scale"):
        PointGoalDemonstrator(0.1, noise_scale=-1.0)
    with pytest.raises(TypeError, match="PointGoalEnv"):
        collect_point_demos("not an env", seed=0)
    with pytest.raises(ValueError, match="max_steps"):
        PointGoalEnv(max_steps=0)


def test_demos_are_a_valid_demo_set(tmp_path):
    demos = collect_point_demos(PointGoalEnv(num_envs=4), seed=0)
    save_demo_set(tmp_path / "point", demos, task="PointGoal", generator={"name": "PointGoalDemonstrator"}, seed=0)
    loaded, meta = load_demo_set(tmp_path / "point", task="PointGoal", env=PointGoalEnv())
    assert meta["success_rate"] == 1.0 and torch.equal(loaded["action"], demos["action"])
    buffer = make_demo_buffer(loaded, PointGoalEnv().reward_fn, batch_size=8)
    assert buffer.sample()["is_demo"].all()
