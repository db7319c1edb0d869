"""Saved policies (torchrl_demo.trainers.checkpoint): ``load_policy(save_policy(...))`` and a recipe
checkpoint loaded as a policy act as the original actor, normaliser statistics included."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_demo.envs.stack_layout import stack_obs_dim
from torchrl_demo.modules import BlockAttentionNet, GoalActor, GoalExploration, RunningNormalizer, make_actor_critic
from torchrl_demo.modules.networks import _ActionScale
from torchrl_demo.objectives import GoalDDPGLoss
from torchrl_demo.testing import PointGoalEnv
from torchrl_demo.trainers import DDPGOptimizers, load_policy, save_checkpoint, save_policy

NORM_BUFFERS = ("sum", "sumsq", "count", "mean", "std")


def env_networks(env: PointGoalEnv, **kwargs):
    """``(policy, actor, critic)`` sized from the env's specs, as recipes/build.py's make_networks."""
    obs, action = env.observation_spec_unbatched, env.action_spec_unbatched
    return make_actor_critic(
        obs["observation"].shape[-1],
        obs["desired_goal"].shape[-1],
        action.space.low,
        action.space.high,
        hidden=(32, 32),
        **kwargs,
    )


def fit_normalizers(actor: GoalActor, obs: torch.Tensor, goal: torch.Tensor) -> None:
    """Statistics far from the initial ones (mean 0, std 1), so that actions depend on them."""
    actor.obs_norm.update(obs * 3 + 1)
    actor.goal_norm.update(goal * 0.5 - 0.2)


def assert_same_normalizers(loaded: GoalActor, actor: GoalActor) -> None:
    for name in ("obs_norm", "goal_norm"):
        a, b = getattr(loaded, name), getattr(actor, name)
        assert (a.size, a.eps, a.clip, a.clip_input) == (b.size, b.eps, b.clip, b.clip_input), name
        for buffer in NORM_BUFFERS:
            assert torch.equal(getattr(a, buffer), getattr(b, buffer)), (name, buffer)


def rollout(env: PointGoalEnv, policy, seed: int = 0):
    env.set_seed(seed)
    with torch.no_grad():
        return env.rollout(env.max_steps, policy, break_when_any_done=False)


def test_mlp_policy_round_trip_on_the_mock_env(tmp_path):
    env = PointGoalEnv(num_envs=8, max_steps=10)
    policy, actor, _ = env_networks(env)
    data = rollout(env, policy)
    fit_normalizers(actor, data["observation"], data["desired_goal"])

    path = save_policy(tmp_path / "run" / "policy.pt", policy)
    loaded = load_policy(path)

    assert isinstance(loaded, TensorDictModule)
    assert loaded.in_keys == policy.in_keys and loaded.out_keys == policy.out_keys
    assert_same_normalizers(loaded.module, actor)
    inputs = data.select("observation", "desired_goal")
    with torch.no_grad():
        expected = policy(inputs.clone())["action"]
    assert torch.equal(loaded(inputs.clone())["action"], expected)
    # the same episodes, step by step, from the same env seed
    original, again = rollout(env, policy, seed=1), rollout(env, loaded, seed=1)
    assert torch.equal(again["action"], original["action"])
    assert torch.equal(again["next", "observation"], original["next", "observation"])
    # ready to act: frozen, in eval mode; and the statistics matter (fresh ones act differently)
    assert not any(p.requires_grad for p in loaded.parameters()) and not loaded.training
    fresh, fresh_actor, _ = env_networks(env)
    fresh_actor.net.load_state_dict(actor.net.state_dict())
    with torch.no_grad():
        assert not torch.allclose(fresh(inputs.clone())["action"], expected)


def test_the_file_holds_the_actor_only_and_no_code(tmp_path):
    env = PointGoalEnv()
    policy, actor, critic = env_networks(env)
    state = torch.load(save_policy(tmp_path / "policy.pt", policy), weights_only=True)
    assert set(state) == {"format", "version", "actor", "in_keys", "out_keys", "state_dict"}
    assert state["state_dict"].keys() == actor.state_dict().keys()
    assert all(t.device.type == "cpu" for t in state["state_dict"].values())


def test_constructor_arguments_are_saved_not_assumed(tmp_path):
    # non-default widths, normaliser options, action bounds and keys; a bare GoalActor
    n_blocks, action_dim = 2, 4
    obs_dim, goal_dim = stack_obs_dim(n_blocks), 3 * n_blocks
    net = BlockAttentionNet(n_blocks, action_dim, query_hidden=(16,), hidden=(32, 24))
    actor = GoalActor(
        net,
        RunningNormalizer(obs_dim, eps=0.05, clip=3.0, clip_input=50.0),
        RunningNormalizer(goal_dim, eps=0.2, clip=2.0, clip_input=10.0),
        _ActionScale(torch.tensor([-1.0, -2.0, 0.0, -0.5]), torch.tensor([1.0, 2.0, 3.0, 0.5])),
    )
    g = torch.Generator().manual_seed(0)
    obs, goal = torch.randn(256, obs_dim, generator=g), torch.randn(256, goal_dim, generator=g)
    fit_normalizers(actor, obs, goal)

    loaded = load_policy(save_policy(tmp_path / "policy.pt", actor, in_keys=["obs", "goal"], out_keys=["act"]))

    assert loaded.in_keys == ["obs", "goal"] and loaded.out_keys == ["act"]
    assert repr(loaded.module.net) == repr(net)
    assert_same_normalizers(loaded.module, actor)
    assert torch.equal(loaded.module.scale.center, actor.scale.center)
    assert torch.equal(loaded.module.scale.half_range, actor.scale.half_range)
    with torch.no_grad():
        expected = actor(obs, goal)
    assert torch.equal(loaded(TensorDict(obs=obs, goal=goal, batch_size=[256]))["act"], expected)


@pytest.mark.parametrize("kind", ["mlp", "attention"])
def test_a_recipe_checkpoint_loads_as_a_policy(tmp_path, kind):
    n_blocks = 4
    obs_dim, goal_dim = (stack_obs_dim(n_blocks), 3 * n_blocks) if kind == "attention" else (5, 3)
    policy, actor, critic = make_actor_critic(
        obs_dim,
        goal_dim,
        -torch.ones(4),
        torch.ones(4),
        hidden=(32, 32),
        norm_eps=0.02,
        norm_clip=4.0,
        actor=kind,
        n_blocks=n_blocks if kind == "attention" else None,
        critics=2,
        critic_layer_norm=True,
    )
    g = torch.Generator().manual_seed(1)
    obs, goal = torch.randn(128, obs_dim, generator=g), torch.randn(128, goal_dim, generator=g)
    fit_normalizers(actor, obs, goal)
    loss = GoalDDPGLoss(actor, critic)
    optim = DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3)
    config = {"env.task": "PointGoal", "agent.norm_eps": 0.02, "agent.norm_clip": 4.0}
    path = save_checkpoint(tmp_path / "best.pt", loss=loss, optim=optim, extra={"epoch": 3, "config": config})

    loaded = load_policy(path)

    assert loaded.in_keys == ["observation", "desired_goal"] and loaded.out_keys == ["action"]
    assert repr(loaded.module.net) == repr(actor.net)
    assert_same_normalizers(loaded.module, actor)
    inputs = TensorDict(observation=obs, desired_goal=goal, batch_size=[128])
    with torch.no_grad():
        assert torch.equal(loaded(inputs.clone())["action"], policy(inputs.clone())["action"])


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no policy file at .*missing\.pt"):
        load_policy(tmp_path / "missing.pt")
    policy, actor, critic = env_networks(PointGoalEnv())
    good = save_policy(tmp_path / "policy.pt", policy)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"cut\.pt is not a readable policy file"):
        load_policy(cut)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match=r"foreign\.pt is neither a policy file .* nor a torchrl-demo checkpoint"):
        load_policy(foreign)
    loss = GoalDDPGLoss(actor, critic)
    no_config = save_checkpoint(
        tmp_path / "no_config.pt", loss=loss, optim=DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3), extra={"epoch": 1}
    )
    with pytest.raises(ValueError, match=r"no_config\.pt has no agent\.norm_eps, agent\.norm_clip"):
        load_policy(no_config)
    state = torch.load(good, weights_only=True)
    state["state_dict"]["net.0.weight"] = torch.zeros(7, 7)
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match=r"(?s)the actor in .*mismatch\.pt cannot be rebuilt: .*net\.0\.weight"):
        load_policy(tmp_path / "mismatch.pt")


def test_actors_the_arguments_cannot_describe_are_refused_when_saving(tmp_path):
    policy, actor, _ = env_networks(PointGoalEnv())
    tanh = GoalActor(nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 2)), actor.obs_norm, actor.goal_norm, actor.scale)
    with pytest.raises(TypeError, match="not one its constructor arguments rebuild"):
        save_policy(tmp_path / "tanh.pt", tanh)
    explore = TensorDictSequential(policy, GoalExploration(-torch.ones(2), torch.ones(2)))
    with pytest.raises(TypeError, match="expected a GoalActor or a TensorDictModule wrapping one"):
        save_policy(tmp_path / "explore.pt", explore)
    assert not (tmp_path / "tanh.pt").exists() and not (tmp_path / "explore.pt").exists()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_gpu_actor_saves_and_loads_on_either_device(tmp_path):
    env = PointGoalEnv(num_envs=4)
    policy, actor, _ = env_networks(env)
    fit_normalizers(actor, torch.randn(64, 3), torch.randn(64, 2))
    inputs = rollout(env, policy).select("observation", "desired_goal")
    with torch.no_grad():
        expected = policy(inputs.clone())["action"]
    path = save_policy(tmp_path / "policy.pt", policy.to("cuda"))
    on_cpu, on_gpu = load_policy(path), load_policy(path, device="cuda")
    assert torch.equal(on_cpu(inputs.clone())["action"], expected)
    assert next(on_gpu.parameters()).device.type == "cuda"
    assert torch.allclose(on_gpu(inputs.clone().to("cuda"))["action"].cpu(), expected, atol=1e-5)
