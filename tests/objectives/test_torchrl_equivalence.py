"""GoalDDPGLoss and the same method on TorchRL's own DDPGLoss give the same updates; the TorchRL
pieces (clipped TD(0), action penalty, combination, tied target buffers) on their own."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate

from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import (
    ActionL2Loss,
    ClippedTD0Estimator,
    CombinedLoss,
    GoalDDPGLoss,
    QFilteredBCLoss,
    tie_target_buffers,
    torchrl_method_loss,
    value_bounds,
)

OBS, GOAL = 4, 3
LOW, HIGH = torch.tensor([-1.0, 0.0, -3.0]), torch.tensor([1.0, 2.0, -1.0])  # not symmetric about 0
GAMMA, LAMBDA_RL, ACTION_L2, POLYAK = 0.98, 0.5, 0.7, 0.95


def nets(seed=0):
    torch.manual_seed(seed)
    policy, actor, critic = make_actor_critic(OBS, GOAL, LOW, HIGH, hidden=(32, 32))
    return policy, actor, critic


def batch(seed, n=24, n_demo=10):
    g = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[:3] = True
    return TensorDict(
        {
            "observation": torch.randn(n, OBS, generator=g),
            "desired_goal": torch.randn(n, GOAL, generator=g),
            "action": LOW + (HIGH - LOW) * torch.rand(n, 3, generator=g),
            "is_demo": torch.arange(n) >= n - n_demo,
            "next": {
                "observation": torch.randn(n, OBS, generator=g),
                "desired_goal": torch.randn(n, GOAL, generator=g),
                "reward": -(torch.rand(n, 1, generator=g) > 0.5).float(),
                "terminated": terminated,
                "truncated": ~terminated,
                "done": torch.ones(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def torchrl_method(policy, critic, *, target_range, lambda_rl=LAMBDA_RL, action_l2=ACTION_L2):
    """The method as docs/guide.md composes it from TorchRL's DDPGLoss (the library's factory)."""
    return torchrl_method_loss(
        policy,
        critic,
        action_low=LOW,
        action_high=HIGH,
        gamma=GAMMA,
        target_range=target_range,
        lambda_rl=lambda_rl,
        action_l2=action_l2,
        tau=1 - POLYAK,
    )


def adam(actor, critic):
    return [torch.optim.Adam(actor.net.parameters(), lr=1e-3), torch.optim.Adam(critic.net.parameters(), lr=1e-3)]


def step(loss, optims, td):
    out = loss(td)
    for opt in optims:
        opt.zero_grad(set_to_none=True)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    for opt in optims:
        opt.step()
    return out


def weights(*modules):
    return torch.cat([p.detach().reshape(-1) for m in modules for p in m.parameters()])


def flat_net(params):
    """The ``net`` weights of a TorchRL loss's (target) parameters, in ``net.parameters()`` order."""
    return torch.cat([p.reshape(-1) for p in params["module", "net"].values(True, True)])


def test_goal_ddpg_loss_and_the_torchrl_composition_give_identical_updates():
    target_range = value_bounds((-1.0, 0.0), GAMMA)
    _, actor_a, critic_a = nets()
    goal = GoalDDPGLoss(
        actor_a,
        critic_a,
        gamma=GAMMA,
        target_range=target_range,
        action_l2=ACTION_L2,
        lambda_rl=LAMBDA_RL,
        lambda_bc=None,
        q_filter=True,
    )
    policy_b, actor_b, critic_b = nets()
    trl, ddpg, updater = torchrl_method(policy_b, critic_b, target_range=target_range)
    optim_a, optim_b = adam(actor_a, critic_a), adam(actor_b, critic_b)
    data = torch.Generator().manual_seed(5)
    for norm in (actor_a, actor_b):  # the same normaliser statistics
        norm.obs_norm.update(torch.randn(200, OBS, generator=torch.Generator().manual_seed(9)) * 2 + 1)
    assert (goal.value_target(batch(0)) == 0).any(), "the test should clip some targets"
    accepted = []
    for i in range(8):
        td = batch(i)
        out_a, out_b = step(goal, optim_a, td.clone()), step(trl, optim_b, td.clone())
        assert torch.allclose(out_a["loss_value"], out_b["loss_value"], rtol=1e-5, atol=1e-7), i
        assert torch.allclose(out_a["loss_actor"], out_b["loss_actor"] + out_b["loss_action_l2"], rtol=1e-5, atol=1e-7), i
        assert torch.allclose(out_a["loss_bc"], out_b["loss_bc"], rtol=1e-5, atol=1e-7), i
        assert out_a["bc_accept"] == out_b["bc_accept"] and out_a["demo_rows"] == out_b["demo_rows"] == 10
        accepted.append(float(out_a["bc_accept"]))
        if i % 2 == 1:
            goal.update_targets()
            updater.step()
        if i == 3:  # new statistics mid-run: both target networks must see them
            x = torch.randn(100, OBS, generator=data) * 3 - 2
            actor_a.obs_norm.update(x)
            actor_b.obs_norm.update(x)
    assert any(0 < a < 1 for a in accepted), "the Q-filter should accept some demo rows and reject others"
    assert torch.allclose(weights(actor_a.net, critic_a.net), weights(actor_b.net, critic_b.net), atol=1e-6)
    target_a = weights(goal.target_actor.net, goal.target_critic.net)
    target_b = torch.cat([flat_net(ddpg.target_actor_network_params), flat_net(ddpg.target_value_network_params)])
    assert torch.allclose(target_a, target_b, atol=1e-6)
    assert not torch.allclose(target_a, weights(actor_a.net, critic_a.net), atol=1e-4), "targets lag the online nets"


def const_net(net, value=None, bias=None):
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        if value is not None:
            net[-1].bias.fill_(value)
        if bias is not None:
            net[-1].bias.copy_(bias)


def ddpg_with_clipped_td0(target_range, gamma=0.9):
    policy, actor, critic = nets()
    value = ValueOperator(critic, in_keys=["observation", "desired_goal", "action"])
    ddpg = tie_target_buffers(DDPGLoss(policy, value, delay_actor=True, delay_value=True))
    ddpg.make_value_estimator(ClippedTD0Estimator, gamma=gamma, value_network=ddpg.actor_critic, target_range=target_range)
    return ddpg, actor, critic


@pytest.mark.parametrize(
    "reward_range, reward, q_next, expected",
    [
        ((0.0, 1.0), 1.0, 100.0, 10.0),
        ((0.0, 1.0), 0.0, -5.0, 0.0),
        ((0.0, 1.0), 1.0, 3.0, 1.0 + 0.9 * 3.0),
        ((-1.0, 3.0), 3.0, 100.0, 30.0),
        ((-1.0, 3.0), -1.0, -100.0, -10.0),
        ((-1.0, 3.0), 3.0, 20.0, 3.0 + 18.0),
    ],
)
def test_clipped_td0_follows_the_reward_range(reward_range, reward, q_next, expected):
    ddpg, _, _ = ddpg_with_clipped_td0(value_bounds(reward_range, 0.9))
    SoftUpdate(ddpg, tau=0.05)
    for p in ddpg.target_value_network_params["module", "net"].values(True, True):
        p.data.zero_()
    ddpg.target_value_network_params["module", "net", "4", "bias"].data.fill_(q_next)
    td = batch(0)
    td["next", "reward"].fill_(reward)
    td["next", "terminated"].zero_()
    assert torch.allclose(ddpg(td)["target_value"], torch.full((24,), expected))


def test_the_torchrl_target_uses_the_target_actor():
    ddpg, actor, critic = ddpg_with_clipped_td0((-100.0, 100.0), gamma=0.5)
    # critic reads the scaled action only; Q = relu(sum of the scaled action) through one unit
    with torch.no_grad():
        for name, p in ddpg.target_value_network_params["module", "net"].items(True, True):
            p.data.zero_()
        w = ddpg.target_value_network_params["module", "net", "0", "weight"]
        w.data[:, -3:] = 1.0
        ddpg.target_value_network_params["module", "net", "4", "weight"].data[0, 0] = 1.0
        ddpg.target_value_network_params["module", "net", "2", "weight"].data[0, 0] = 1.0
        # target actor at the centre of the bounds (scaled action 0); the online actor at 0.5 of each half-width
        for p in ddpg.target_actor_network_params["module", "net"].values(True, True):
            p.data.zero_()
        const_net(actor.net, bias=torch.atanh(torch.full((3,), 0.5)))
    td = batch(1)
    td["next", "terminated"].zero_()
    # target actor: Q' = relu(0) = 0, so y = r; the online actor would give y = r + 0.5 * 1.5
    assert torch.allclose(ddpg(td)["target_value"], td["next", "reward"].squeeze(-1))


def test_tied_target_buffers_follow_the_normaliser():
    policy, actor, critic = nets()
    value = ValueOperator(critic, in_keys=["observation", "desired_goal", "action"])
    untied = DDPGLoss(policy, value, delay_actor=True, delay_value=True)
    tied = tie_target_buffers(DDPGLoss(policy, value, delay_actor=True, delay_value=True))
    for loss in (untied, tied):
        SoftUpdate(loss, tau=0.05)
    actor.obs_norm.update(torch.randn(50, OBS) + 4.0)
    key = ("module", "obs_norm", "mean")
    for name in ("target_actor_network_params", "target_value_network_params"):
        # TorchRL's own targets keep the statistics of construction time: SoftUpdate moves parameters only
        assert torch.equal(getattr(untied, name)[key], torch.zeros(OBS))
        assert torch.equal(getattr(tied, name)[key], actor.obs_norm.mean)
    with pytest.raises(ValueError, match="has no target parameters"):
        tie_target_buffers(DDPGLoss(policy, value, delay_actor=False, delay_value=False))


class FixedActor(torch.nn.Module):
    """Outputs the same action for every row (a parameter, so gradients can be checked)."""

    def __init__(self, action):
        super().__init__()
        self.action = torch.nn.Parameter(torch.as_tensor(action, dtype=torch.float32))

    def forward(self, observation):
        return self.action.expand(observation.shape[0], -1)


@pytest.mark.parametrize("action, expected", [((2.0, 1.0), 1.0), ((1.0, -1.0), 0.0), ((0.0, -2.0), (1 + 0.25) / 2)])
def test_action_l2_with_bounds_not_symmetric_about_zero(action, expected):
    from tensordict.nn import TensorDictModule

    # low (0, -3), high (2, 1): centre (1, -1), half-width (1, 2)
    actor = TensorDictModule(FixedActor(action), in_keys=["observation"], out_keys=["action"])
    loss = ActionL2Loss(actor, low=torch.tensor([0.0, -3.0]), high=torch.tensor([2.0, 1.0]), weight=3.0)
    out = loss(TensorDict({"observation": torch.zeros(5, 1)}, [5]))
    assert out["loss_action_l2"].item() == pytest.approx(3.0 * expected)
    out["loss_action_l2"].backward()
    # d/da of 3 * mean_dims ((a - c) / h)^2 = 3 * 2 (a - c) / h^2 / 2
    a = torch.tensor(action)
    assert torch.allclose(actor.module.action.grad, 3.0 * (a - torch.tensor([1.0, -1.0])) / torch.tensor([1.0, 4.0]))
    with pytest.raises(ValueError, match="high > low"):
        ActionL2Loss(actor, low=torch.ones(2), high=torch.ones(2))


def test_combined_loss_weights_named_terms_and_refuses_collisions():
    ddpg, actor, critic = ddpg_with_clipped_td0((-50.0, 0.0))
    SoftUpdate(ddpg, tau=0.05)
    td = batch(2)
    plain = ddpg(td.clone())
    both = CombinedLoss([ddpg, QFilteredBCLoss.from_loss_module(ddpg)], weights={"loss_actor": 0.25})(td.clone())
    assert torch.allclose(both["loss_actor"], 0.25 * plain["loss_actor"])
    assert torch.allclose(both["loss_value"], plain["loss_value"]) and "loss_bc" in both.keys()
    with pytest.raises(KeyError, match="writes 'loss_bc', which another loss wrote too"):
        bc = QFilteredBCLoss.from_loss_module(ddpg)
        CombinedLoss([bc, QFilteredBCLoss.from_loss_module(ddpg)])(td.clone())
    with pytest.raises(KeyError, match=r"weights for \['loss_actr'\] but no loss returns them"):
        CombinedLoss([ddpg], weights={"loss_actr": 0.1})(td.clone())
    with pytest.raises(ValueError, match="weights must map loss_"):
        CombinedLoss([ddpg], weights={"q_value": 0.1})
    with pytest.raises(TypeError, match="non-empty list of LossModules"):
        CombinedLoss([])
    with pytest.raises(ValueError, match="target_range is required"):
        ClippedTD0Estimator(gamma=0.9, value_network=ddpg.actor_critic, target_range=None)


def test_clipped_td0_in_td3():
    from torchrl.data import Bounded
    from torchrl.objectives import TD3Loss

    policy, actor, critic = nets()
    value = ValueOperator(critic, in_keys=["observation", "desired_goal", "action"])
    td3 = TD3Loss(policy, value, action_spec=Bounded(LOW, HIGH, shape=(3,)))
    td3.make_value_estimator(ClippedTD0Estimator, gamma=0.9, value_network=None, target_range=(-0.5, -0.4))
    SoftUpdate(td3, tau=0.05)
    td = batch(3)
    td["next", "reward"].fill_(-1.0)  # y = -1 + 0.9 Q' with Q' near 0 at initialisation: clipped to -0.5
    assert torch.equal(td3(td)["target_value"], torch.full((24,), -0.5))
