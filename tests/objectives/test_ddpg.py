import pytest
import torch
from tensordict import TensorDict

from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, value_bounds


def make(B=8, gamma=0.98, low=(-1.0, -1.0), high=(1.0, 1.0), **kw):
    _, actor, critic = make_actor_critic(3, 2, torch.tensor(low), torch.tensor(high), hidden=(8,))
    kw = {"lambda_bc": 0.0, "target_range": value_bounds((-1.0, 0.0), gamma), **kw}
    loss = GoalDDPGLoss(actor, critic, gamma=gamma, **kw)
    td = TensorDict(
        {
            "observation": torch.randn(B, 3),
            "desired_goal": torch.randn(B, 2),
            "action": torch.rand(B, 2) * 2 - 1,
            "next": {
                "observation": torch.randn(B, 3),
                "desired_goal": torch.randn(B, 2),
                "reward": -torch.ones(B, 1),
                "terminated": torch.zeros(B, 1, dtype=torch.bool),
                "truncated": torch.ones(B, 1, dtype=torch.bool),
            },
        },
        [B],
    )
    return loss, td


def set_const_q(critic_net, value):
    # a critic whose output is `value` everywhere
    with torch.no_grad():
        for p in critic_net.parameters():
            p.zero_()
        critic_net[-1].bias.fill_(value)


def test_target_is_clipped_and_bootstraps_through_truncation():
    loss, td = make(gamma=0.5)
    set_const_q(loss.target_critic.net, -1.0)
    # r + gamma * Q' = -1 + 0.5 * -1 = -1.5, inside [-1/(1-0.5), 0] = [-2, 0]; truncated rows bootstrap
    assert torch.allclose(loss.value_target(td), torch.full((8, 1), -1.5))
    set_const_q(loss.target_critic.net, -10.0)
    assert torch.allclose(loss.value_target(td), torch.full((8, 1), -2.0))  # clipped low
    set_const_q(loss.target_critic.net, 10.0)
    td["next", "reward"].zero_()
    assert torch.allclose(loss.value_target(td), torch.zeros(8, 1))  # clipped at 0
    td["next", "terminated"][:4] = True
    set_const_q(loss.target_critic.net, -1.0)
    target = loss.value_target(td)
    assert torch.allclose(target[:4], torch.zeros(4, 1)) and torch.allclose(target[4:], torch.full((4, 1), -0.5))


def test_unclipped_target():
    loss, td = make(gamma=0.5, target_range=None)
    set_const_q(loss.target_critic.net, -10.0)
    assert torch.allclose(loss.value_target(td), torch.full((8, 1), -6.0))


@pytest.mark.parametrize(
    "reward_range, reward, q_next, expected",
    [
        # {0, 1} rewards (stacking success): values in [0, 1/(1-0.9)] = [0, 10]
        ((0.0, 1.0), 1.0, 100.0, 10.0),
        ((0.0, 1.0), 0.0, -5.0, 0.0),
        ((0.0, 1.0), 1.0, 3.0, 1.0 + 0.9 * 3.0),
        # {-1, ..., 3} rewards (stacking step reward, 4 blocks): values in [-10, 30]
        ((-1.0, 3.0), 3.0, 100.0, 30.0),
        ((-1.0, 3.0), -1.0, -100.0, -10.0),
        ((-1.0, 3.0), 3.0, 20.0, 3.0 + 18.0),
    ],
)
def test_target_clipping_follows_the_reward_range(reward_range, reward, q_next, expected):
    assert value_bounds(reward_range, 0.9) == pytest.approx({(0.0, 1.0): (0.0, 10.0), (-1.0, 3.0): (-10.0, 30.0)}[reward_range])
    loss, td = make(gamma=0.9, target_range=value_bounds(reward_range, 0.9))
    set_const_q(loss.target_critic.net, q_next)
    td["next", "reward"].fill_(reward)
    assert torch.allclose(loss.value_target(td), torch.full((8, 1), expected))


def test_value_bounds_and_bad_ranges():
    assert value_bounds((-1.0, 0.0), 0.98) == pytest.approx((-50.0, 0.0))
    assert value_bounds((0.5, 2.0), 0.5) == pytest.approx((0.5, 4.0))  # a terminal step can end with r_min alone
    for bad in [(1.0, 0.0), (float("nan"), 0.0), (0.0,), "ab"]:
        with pytest.raises(ValueError, match="reward_range"):
            value_bounds(bad, 0.9)
    with pytest.raises(ValueError, match="gamma"):
        value_bounds((-1.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="target_range must have lo <= hi"):
        make(target_range=(0.0, -1.0))
    with pytest.raises(ValueError, match="target_range must be a pair"):
        make(target_range=5.0)


def test_value_loss_is_mse_and_actor_loss_has_action_penalty():
    # bounds not symmetric about 0: centre (1, -1), half-width (1, 2)
    loss, td = make(action_l2=2.0, low=(0.0, -3.0), high=(2.0, 1.0))
    set_const_q(loss.critic.net, -3.0)
    set_const_q(loss.target_critic.net, -1.0)
    with torch.no_grad():  # pi = centre + half * tanh(b): b = atanh(0.5), atanh(-0.5) -> pi = (1.5, -2)
        for p in loss.actor.net.parameters():
            p.zero_()
        loss.actor.net[-1].bias.copy_(torch.atanh(torch.tensor([0.5, -0.5])))
    out = loss(td)
    target = -1 + 0.98 * -1
    assert torch.allclose(out["loss_value"], torch.tensor((target + 3.0) ** 2))
    pi = loss.actor(td["observation"], td["desired_goal"])
    assert torch.allclose(pi, torch.tensor([1.5, -2.0]).expand(8, 2))
    # ((1.5 - 1) / 1)^2 = 0.25 and ((-2 + 1) / 2)^2 = 0.25: penalty mean 0.25 (pi^2 would give 3.125)
    assert torch.allclose(out["loss_actor"], torch.tensor(3.0 + 2.0 * 0.25))


def test_the_target_uses_the_target_actor():
    # a critic that reads the action only (Q = sum of the scaled action), and online / target actors
    # with different constant outputs: the target must use the target actor's pi'(s_{t+1})
    loss, td = make(gamma=0.5, target_range=None)
    for critic in (loss.critic, loss.target_critic):
        with torch.no_grad():
            for p in critic.net.parameters():
                p.zero_()
            critic.net[0].weight[:, -2:] = 1.0  # hidden = relu(a0 + a1), one unit read out
            critic.net[-1].weight[0, 0] = 1.0
    with torch.no_grad():
        for actor, out in ((loss.actor, 0.5), (loss.target_actor, 0.25)):
            for p in actor.net.parameters():
                p.zero_()
            actor.net[-1].bias.fill_(float(torch.atanh(torch.tensor(out))))
    # target actor: pi' = (0.25, 0.25) -> Q' = 0.5; online: (0.5, 0.5) -> 1.0
    assert torch.allclose(loss.value_target(td), torch.full((8, 1), -1 + 0.5 * 0.5))


def test_actor_loss_does_not_move_the_critic():
    loss, td = make()
    out = loss(td)
    out["loss_actor"].backward()
    assert all(p.grad is None or not p.grad.any() for p in loss.critic.parameters())
    assert any(p.grad is not None and p.grad.any() for p in loss.actor.net.parameters())
    loss.zero_grad()
    loss(td)["loss_value"].backward()
    assert all(p.grad is None or not p.grad.any() for p in loss.actor.net.parameters())


def test_update_targets_polyak():
    loss, _ = make()
    before = [p.clone() for p in loss.target_critic.net.parameters()]
    online = list(loss.critic.net.parameters())
    loss.update_targets(0.95)
    for b, o, t in zip(before, online, loss.target_critic.net.parameters()):
        assert torch.allclose(t, 0.95 * b + 0.05 * o)
    with pytest.raises(ValueError, match="polyak"):
        loss.update_targets(1.5)


def test_keys_can_be_renamed():
    loss, td = make()
    td.rename_key_("desired_goal", "goal")
    td.rename_key_(("next", "desired_goal"), ("next", "goal"))
    loss.set_keys(desired_goal="goal")
    assert "loss_value" in loss(td).keys()


def test_corrupt_and_mismatched_checkpoints_are_clear_errors(tmp_path):
    from torchrl_demo.trainers import DDPGOptimizers, load_checkpoint, save_checkpoint

    loss, _ = make()
    optim = DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3)
    path = save_checkpoint(tmp_path / "ok.pt", loss=loss, optim=optim, extra={"epoch": 1})
    assert load_checkpoint(path, loss=loss, optim=optim) == {"epoch": 1}
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="bad.pt is not a readable checkpoint"):
        load_checkpoint(bad, loss=loss)
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(16,))
    other = GoalDDPGLoss(actor, critic, lambda_bc=0.0)
    with pytest.raises(
        ValueError, match=r"(?s)ok.pt does not match these networks/optimisers: .*size mismatch for actor.net.0.weight"
    ):
        load_checkpoint(path, loss=other)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", loss=loss)
