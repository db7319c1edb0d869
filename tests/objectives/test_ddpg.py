import pytest
import torch
from tensordict import TensorDict

from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss


def make(B=8, gamma=0.98, **kw):
    _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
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
    loss, td = make(gamma=0.5, clip_target=False)
    set_const_q(loss.target_critic.net, -10.0)
    assert torch.allclose(loss.value_target(td), torch.full((8, 1), -6.0))


def test_value_loss_is_mse_and_actor_loss_has_action_penalty():
    loss, td = make(action_l2=2.0)
    set_const_q(loss.critic.net, -3.0)
    set_const_q(loss.target_critic.net, -1.0)
    out = loss(td)
    target = -1 + 0.98 * -1
    assert torch.allclose(out["loss_value"], torch.tensor((target + 3.0) ** 2))
    pi = loss.actor(td["observation"], td["desired_goal"])
    assert torch.allclose(out["loss_actor"], torch.tensor(3.0) + 2.0 * pi.pow(2).mean())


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
    other = GoalDDPGLoss(actor, critic)
    with pytest.raises(ValueError, match=r"(?s)ok.pt does not match these networks/optimisers: .*size mismatch for actor.net.0.weight"):
        load_checkpoint(path, loss=other)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", loss=loss)
