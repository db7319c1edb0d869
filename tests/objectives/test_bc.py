"""Q-filtered behaviour cloning: pure functions on hand-built values, and inside GoalDDPGLoss."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, bc_loss, q_filter, q_filtered_bc


def test_q_filter_is_strict_and_detached():
    q_demo = torch.tensor([[1.0], [-1.0], [0.0]], requires_grad=True)
    q_pi = torch.zeros(3, 1, requires_grad=True)
    mask = q_filter(q_demo, q_pi)
    assert mask.tolist() == [True, False, False] and not mask.requires_grad
    with pytest.raises(ValueError, match="same shape"):
        q_filter(torch.zeros(3, 1), torch.zeros(2, 1))


def test_bc_loss_sums_masked_rows():
    pi = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    a = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    assert bc_loss(pi, a).item() == 3.0
    assert bc_loss(pi, a, torch.tensor([True, False])).item() == 1.0
    assert bc_loss(pi, a, torch.tensor([False, False])).item() == 0.0


def batch(n=6, n_demo=4):
    td = TensorDict(
        {
            "observation": torch.randn(n, 3),
            "desired_goal": torch.randn(n, 2),
            "action": torch.rand(n, 2) * 2 - 1,
            "is_demo": torch.arange(n) >= n - n_demo,
            "next": {
                "observation": torch.randn(n, 3),
                "desired_goal": torch.randn(n, 2),
                "reward": -torch.ones(n, 1),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )
    return td


def linear_critic_loss(**kw):
    # no hidden layer: Q = w . [obs, goal, action]; w = 1 on the first action entry only, so
    # Q(s, a) > Q(s, pi(s)) exactly where a_0 > pi_0
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(16,))
    critic.net = torch.nn.Sequential(torch.nn.Linear(3 + 2 + 2, 1))
    with torch.no_grad():
        critic.net[0].weight.zero_()
        critic.net[0].bias.zero_()
        critic.net[0].weight[0, 5] = 1.0
    return GoalDDPGLoss(actor, critic, **kw)


def test_q_filtered_bc_term_in_the_actor_loss():
    loss = linear_critic_loss(lambda_rl=1e-3, lambda_bc=0.25, q_filter=True, action_l2=1.0)
    td = batch()
    out = loss(td)
    pi = loss.actor(td["observation"], td["desired_goal"]).detach()
    demo = td["is_demo"]
    keep = td["action"][demo, 0] > pi[demo, 0]
    expected_bc = ((pi[demo] - td["action"][demo]).pow(2).sum(-1) * keep).sum()
    assert torch.allclose(out["loss_bc"], 0.25 * expected_bc)
    assert out["demo_rows"] == 4 and torch.isclose(out["bc_accept"], keep.float().mean())
    q_pi = pi[:, 0:1]
    expected_actor = 1e-3 * (-q_pi.mean() + pi.pow(2).mean())
    assert torch.allclose(out["loss_actor"], expected_actor, atol=1e-6)
    gap = (td["action"][demo, 0] - pi[demo, 0]).mean()
    assert torch.allclose(out["q_demo_minus_pi"], gap, atol=1e-6)


def test_without_q_filter_every_demo_row_is_cloned():
    loss = linear_critic_loss(lambda_rl=0.0, lambda_bc=1.0, q_filter=False)
    td = batch()
    out = loss(td)
    pi = loss.actor(td["observation"], td["desired_goal"])
    expected = (pi[td["is_demo"]] - td["action"][td["is_demo"]]).pow(2).sum()
    assert torch.allclose(out["loss_bc"], expected.detach()) and out["bc_accept"] == 1.0
    # plain BC needs no critic: no value loss, and the critic is never called
    assert "loss_value" not in out.keys() and "loss_actor" not in out.keys()


def test_bc_gradient_reaches_the_actor_and_not_the_critic():
    # baselines PR #740: the BC loss was silently overwritten; here it must move the actor
    loss = linear_critic_loss(lambda_rl=0.0, lambda_bc=1.0, q_filter=False)
    td = batch()
    loss(td)["loss_bc"].backward()
    grads = [p.grad.clone() for p in loss.actor.net.parameters()]
    assert any(g.abs().sum() > 0 for g in grads)
    assert all(p.grad is None or not p.grad.any() for p in loss.critic.parameters())
    loss.zero_grad()
    pi = loss.actor(td["observation"], td["desired_goal"])
    (pi[td["is_demo"]] - td["action"][td["is_demo"]]).pow(2).sum().backward()
    for g, p in zip(grads, loss.actor.net.parameters()):
        assert torch.allclose(g, p.grad, atol=1e-6)


def test_bc_needs_the_demo_mask_and_valid_weights():
    loss = linear_critic_loss(lambda_bc=0.1)
    with pytest.raises(KeyError, match=r"GoalDDPGLoss\(lambda_bc=0.1\): the batch has no demo mask 'is_demo'"):
        loss(batch().exclude("is_demo"))
    with pytest.raises(KeyError, match=r"lambda_bc=None\): the batch has no demo mask .* pass lambda_bc=0 to train"):
        linear_critic_loss()(batch().exclude("is_demo"))  # the default is the paper's 1/N_D
    assert "loss_bc" not in linear_critic_loss(lambda_bc=0.0)(batch().exclude("is_demo")).keys()
    with pytest.raises(ValueError, match="lambda_rl and lambda_bc"):
        linear_critic_loss(lambda_bc=-1.0)
    with pytest.raises(ValueError, match="not both 0"):
        linear_critic_loss(lambda_rl=0.0, lambda_bc=0.0)
    with pytest.raises(ValueError, match="bc_reduction"):
        linear_critic_loss(lambda_bc=0.1, bc_reduction="max")


def test_q_filtered_bc_on_hand_built_numbers():
    pi = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.0], [0.0, -1.0]])
    a = torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.5, 1.0], [0.0, 1.0]])  # errors 1, 2, 1, 4
    q_demo = torch.tensor([[2.0], [0.0], [1.0], [-1.0]])
    q_pi = torch.tensor([[1.0], [0.0], [0.0], [0.0]])  # accepted: rows 0 and 2 (row 1 is a tie)
    out = q_filtered_bc(pi, a, q_demo, q_pi)
    assert out["loss_bc"].item() == pytest.approx((1 + 1) / 4)  # default weight 1/N_D
    assert out["bc_accept"].item() == 0.5 and out["bc_error"].item() == pytest.approx(8 / 4)
    assert out["q_demo_minus_pi"].item() == pytest.approx((1 + 0 + 1 - 1) / 4)
    assert q_filtered_bc(pi, a, q_demo, q_pi, lambda_bc=0.5)["loss_bc"].item() == pytest.approx(1.0)
    assert q_filtered_bc(pi, a, q_demo, q_pi, lambda_bc=1.0, reduction="mean")["loss_bc"].item() == pytest.approx(1.0)
    # the default weight normalises per demo row once: the mean over the 2 accepted rows, not that / N_D
    assert q_filtered_bc(pi, a, q_demo, q_pi, reduction="mean")["loss_bc"].item() == pytest.approx((1 + 1) / 2)
    assert q_filtered_bc(pi, a, None, None, use_q_filter=False, lambda_bc=1.0)["loss_bc"].item() == 8.0
    none = q_filtered_bc(pi, a, q_demo - 10, q_pi, reduction="mean")
    assert none["loss_bc"].item() == 0.0 and none["bc_accept"].item() == 0.0
    with pytest.raises(ValueError, match="needs Q"):
        q_filtered_bc(pi, a, None, None)
    with pytest.raises(ValueError, match="reduction"):
        q_filtered_bc(pi, a, q_demo, q_pi, reduction="max")


def test_bc_gradient_flows_only_through_accepted_rows():
    pi = torch.randn(5, 3, requires_grad=True)
    a = torch.randn(5, 3)
    q_demo = torch.tensor([[1.0], [-1.0], [1.0], [-1.0], [1.0]], requires_grad=True)
    q_pi = torch.zeros(5, 1, requires_grad=True)
    q_filtered_bc(pi, a, q_demo, q_pi, lambda_bc=1.0)["loss_bc"].backward()
    accepted = torch.tensor([True, False, True, False, True])
    assert torch.allclose(pi.grad[accepted], 2 * (pi - a)[accepted].detach())
    assert not pi.grad[~accepted].any()
    assert q_demo.grad is None and q_pi.grad is None  # no gradient through the mask


def test_demo_rows_enter_the_critic_loss():
    loss = linear_critic_loss(lambda_rl=1e-3, lambda_bc=1 / 4)
    td = batch()
    base = loss(td)["loss_value"]
    changed = td.clone()
    changed["next", "reward"][td["is_demo"]] = 0.0  # only demo rows differ
    assert not torch.allclose(loss(changed)["loss_value"], base)
    target = loss.value_target(td)
    q = loss.critic(td["observation"], td["desired_goal"], td["action"])
    assert torch.allclose(base, (target - q).pow(2).mean())  # the MSE over all rows, demos included


def test_both_losses_have_the_same_default_bc_weight_one_over_n_demo():
    # GoalDDPGLoss and QFilteredBCLoss default to lambda_bc=None = 1/N_D of each batch (the paper's
    # weight, following the number of demo rows, e.g. --demo.batch-size), with the same filter
    from tensordict.nn import TensorDictModule
    from torchrl.modules import ValueOperator

    from torchrl_demo.objectives import QFilteredBCLoss

    goal = linear_critic_loss(lambda_rl=1e-3)
    bc = QFilteredBCLoss(
        TensorDictModule(goal.actor, in_keys=["observation", "desired_goal"], out_keys=["action"]),
        ValueOperator(goal.critic, in_keys=["observation", "desired_goal", "action"]),
    )
    for n_demo in (2, 4):
        td = batch(n=6, n_demo=n_demo)
        out_goal, out_bc = goal(td), bc(td)
        pi = goal.actor(td["observation"], td["desired_goal"]).detach()
        demo = td["is_demo"]
        keep = td["action"][demo, 0] > pi[demo, 0]
        expected = ((pi[demo] - td["action"][demo]).pow(2).sum(-1) * keep).sum() / n_demo
        assert torch.allclose(out_goal["loss_bc"], expected) and torch.allclose(out_bc["loss_bc"], expected)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_goal_ddpg_loss_outputs_stay_on_the_batch_device():
    loss = linear_critic_loss(lambda_rl=1e-3).cuda()
    out = loss(batch().cuda())
    assert {v.device.type for v in out.values()} == {"cuda"} and out["demo_rows"] == 4
