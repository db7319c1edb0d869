"""The critic options against over-estimation: clipped double Q, LayerNorm, the Q-filter margin,
critic-only weight decay. Hand-set Q values pin each one's maths."""

import pytest
import torch
from torch import nn

from recipes.build import build
from recipes.config import Config
from tests.objectives.test_ddpg import make
from torchrl_demo.modules import QEnsemble, make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, q_filter, q_filtered_bc, value_bounds
from torchrl_demo.trainers import DDPGOptimizers


def batch(B=6, demo=None):
    """test_ddpg's batch (obs 3, goal 2, action 2, reward -1), with a demo mask."""
    _, td = make(B=B)
    if demo is not None:
        td["is_demo"] = demo
    return td


def const(net: nn.Sequential, value: float) -> None:
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net[-1].bias.fill_(value)


def twin_loss(**kw):
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,), critics=2)
    return GoalDDPGLoss(actor, critic, gamma=0.5, target_range=value_bounds((-1.0, 0.0), 0.5), **kw)


def test_twin_critic_outputs_one_value_per_network():
    _, _, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,), critics=2)
    assert isinstance(critic.net, QEnsemble)
    assert critic(torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4, 2)).shape == (4, 2)


def test_clipped_double_q_target_takes_the_smaller_target_critic():
    loss = twin_loss(lambda_bc=0.0)
    const(loss.target_critic.net.nets[0], -1.0)
    const(loss.target_critic.net.nets[1], -0.2)
    # y = r + gamma * min(Q1', Q2') = -1 + 0.5 * -1 = -1.5 (with Q2' alone it would be -1.1)
    assert torch.allclose(loss.value_target(batch()), torch.full((6, 1), -1.5))


def test_clipped_double_q_critic_loss_is_the_sum_of_both_mses():
    loss = twin_loss(lambda_bc=0.0)
    const(loss.critic.net.nets[0], -1.0)
    const(loss.critic.net.nets[1], -2.0)
    td = batch()
    td["value_target"] = torch.full((6, 1), -1.5)
    out = loss(td)
    assert out["loss_value"].item() == pytest.approx(0.5**2 + 0.5**2)
    assert out["q_value"].item() == pytest.approx(-2.0)  # the pessimistic value is reported


def ramp(net: nn.Sequential, base: float, slope: float) -> None:
    """Q = base + slope * relu(a_x - 0.5): input 5 is the action's x (bounds [-1, 1]: unscaled)."""
    const(net, base)
    with torch.no_grad():
        net[0].weight[0, 5] = 1.0
        net[0].bias[0] = -0.5
        net[-1].weight[0, 0] = slope


def test_clipped_double_q_filter_compares_the_minimum_of_both_critics():
    # Q1 = -1 + 2 relu(a_x - 0.5) rates the demo actions with a_x > 0.5 above the actor's (a = 0: -1);
    # Q2 = -0.5 - 10 relu(a_x - 0.5) rates them far below. min(Q1, Q2): demo rows a_x > 0.5 below
    # min Q(s, pi) = min(-1, -0.5) = -1, the other demo rows tied with it.
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,), critics=2)
    ramp(critic.net.nets[0], -1.0, 2.0)
    ramp(critic.net.nets[1], -0.5, -10.0)
    with torch.no_grad():  # the actor outputs 0
        for p in actor.net.parameters():
            p.zero_()
    td = batch(demo=torch.ones(6, dtype=torch.bool))
    td["action"] = torch.tensor([[0.9, 0.0], [0.8, 0.0], [0.0, 0.0], [-0.5, 0.0], [0.95, 0.0], [0.1, 0.0]])
    td["value_target"] = torch.full((6, 1), -1.0)

    def accept(**kw):
        return GoalDDPGLoss(actor, critic, gamma=0.5, lambda_bc=None, **kw)(td)["bc_accept"].item()

    assert accept() == pytest.approx(0.0)  # Q1 alone would accept the three rows with a_x > 0.5
    single = GoalDDPGLoss(
        actor, type(critic)(critic.net.nets[0], critic.obs_norm, critic.goal_norm, critic.scale), gamma=0.5, lambda_bc=None
    )
    assert single(td)["bc_accept"].item() == pytest.approx(3 / 6)
    assert accept(q_filter_margin=0.5) == pytest.approx(3 / 6)  # the ties, not the rows the minimum rejects


def test_q_filter_margin():
    q_demo = torch.tensor([[-1.0], [-1.2], [-2.0]])
    q_pi = torch.full((3, 1), -1.1)
    assert q_filter(q_demo, q_pi).tolist() == [True, False, False]
    assert q_filter(q_demo, q_pi, margin=0.15).tolist() == [True, True, False]
    with pytest.raises(ValueError, match="margin"):
        q_filter(q_demo, q_pi, margin=-1.0)
    out = q_filtered_bc(torch.zeros(3, 2), torch.ones(3, 2), q_demo, q_pi, margin=0.15)
    assert out["bc_accept"].item() == pytest.approx(2 / 3)
    assert out["loss_bc"].item() == pytest.approx((2 + 2) / 3)  # sum of the accepted rows' errors / N_D


def test_critic_layer_norm_normalises_each_hidden_layer():
    _, _, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8, 4), critic_layer_norm=True)
    norms = [m for m in critic.net if isinstance(m, nn.LayerNorm)]
    assert [n.normalized_shape for n in norms] == [(8,), (4,)]
    with torch.no_grad():
        x = torch.randn(5, 7) * 100
        h = critic.net[1](critic.net[0](x))
    assert torch.allclose(h.mean(-1), torch.zeros(5), atol=1e-5)
    _, _, plain = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8, 4))
    assert not any(isinstance(m, nn.LayerNorm) for m in plain.net)


def test_critic_weight_decay_reaches_the_critic_only():
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, lambda_bc=0.0)
    optim = DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3, weight_decay=0.0, critic_weight_decay=5e-3)
    assert optim.actor.param_groups[0]["weight_decay"] == 0.0
    assert optim.critic.param_groups[0]["weight_decay"] == 5e-3
    both = DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3, weight_decay=1e-2)
    assert both.critic.param_groups[0]["weight_decay"] == 1e-2


def test_the_recipe_options_reach_the_critic_and_the_loss(tmp_path):
    pytest.importorskip("gymnasium_robotics")
    cfg = Config()
    cfg.env.task, cfg.env.max_episode_steps = "FetchReach-v4", 50
    cfg.agent.critics, cfg.agent.critic_layer_norm, cfg.agent.q_filter_margin = 2, True, 0.25
    cfg.agent.critic_weight_decay = 5e-3
    cfg.train.collect = True
    cfg.log.out_dir = str(tmp_path)
    c = build(cfg)
    try:
        assert isinstance(c.loss.critic.net, QEnsemble) and isinstance(c.loss.target_critic.net, QEnsemble)
        assert any(isinstance(m, nn.LayerNorm) for m in c.loss.critic.net.nets[1])
        assert c.loss.q_filter_margin == 0.25
        assert c.optim.critic.param_groups[0]["weight_decay"] == 5e-3
        assert c.optim.actor.param_groups[0]["weight_decay"] == 0.0
    finally:
        if c.collector is not None:
            c.collector.shutdown()
        c.env.close()
        c.eval_env.close()


def test_under_bfloat16_autocast_the_q_filter_decides_as_in_float32():
    # |Q| near 20 with action-dependent differences of about 0.01: a bfloat16 Q (spacing 0.125 there) ties
    # almost every comparison, and the strict filter then rejects the ties (acceptance 0.50 -> 0.03)
    torch.manual_seed(0)
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(64, 64), critics=2)
    with torch.no_grad():
        for net in critic.net.nets:
            net[-1].weight.mul_(0.5)
            net[-1].bias.fill_(-20.0)
    loss = GoalDDPGLoss(actor, critic, lambda_bc=None, gamma=0.98)
    td = batch(B=1024, demo=torch.ones(1024, dtype=torch.bool))

    def decisions(autocast: bool):
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            _, q_pi = loss.actor_terms(td)
            q = critic(td["observation"], td["desired_goal"], td["action"]).amin(-1, keepdim=True)
            target = loss.value_target(td)
        assert q.dtype == q_pi.dtype == target.dtype == torch.float32
        return q_filter(q, q_pi)

    exact, mixed = decisions(False), decisions(True)
    assert 0.3 < exact.float().mean() < 0.7  # a filter with work to do
    assert (exact == mixed).float().mean() >= 0.98
    assert abs(exact.float().mean() - mixed.float().mean()) < 0.02


def test_q_filter_with_demonstration_returns_takes_the_larger_of_critic_and_return():
    q_demo = torch.tensor([[-1.0], [-1.2], [-2.0], [-3.0]])
    q_pi = torch.full((4, 1), -1.1)
    returns = torch.tensor([[-5.0], [-1.0], [-1.2], [-1.1]])
    out = q_filtered_bc(torch.zeros(4, 2), torch.ones(4, 2), q_demo, q_pi, demo_return=returns)
    # row 0: the critic alone; rows 1: the return beats the actor; 2, 3: neither does (ties are rejected)
    assert out["bc_accept"].item() == pytest.approx(2 / 4)
    assert out["loss_bc"].item() == pytest.approx((2 + 2) / 4)
    assert out["q_demo_minus_pi"].item() == pytest.approx(float((q_demo - q_pi).mean()))  # the critic's own gap

    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, gamma=0.5, q_filter_return=True)
    const(loss.critic.net, -1.0)  # every action is worth -1 to the critic: the strict filter alone takes none
    td = batch(demo=torch.tensor([True, True, True, False, False, False]))
    td["return_to_go"] = torch.tensor([[-0.5], [-1.0], [-3.0], [0.0], [0.0], [0.0]])
    assert loss(td)["bc_accept"].item() == pytest.approx(1 / 3)  # only the demo row whose return beats -1
    with pytest.raises(KeyError, match="HERSampler\\(return_gamma=gamma\\)"):
        loss(batch(demo=torch.tensor([True, True, True, False, False, False])))
    with pytest.raises(ValueError, match="needs q_filter=True"):
        GoalDDPGLoss(actor, critic, q_filter=False, q_filter_return=True)
