"""QFilteredBCLoss composed with TorchRL's own DDPGLoss and TD3Loss."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import ValueOperator
from torchrl.objectives import DDPGLoss, TD3Loss

from torchrl_demo.objectives import QFilteredBCLoss, q_filtered_bc

N, N_DEMO, OBS, ACT = 8, 5, 4, 2


class Critic(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(OBS + ACT, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))

    def forward(self, obs, action):
        return self.net(torch.cat([obs, action], -1))


def networks():
    torch.manual_seed(0)
    actor = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(OBS, 16), torch.nn.Tanh(), torch.nn.Linear(16, ACT), torch.nn.Tanh()),
        in_keys=["observation"],
        out_keys=["action"],
    )
    critic = ValueOperator(Critic(), in_keys=["observation", "action"])
    return actor, critic


def batch():
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "observation": torch.randn(N, OBS, generator=g),
            "action": torch.rand(N, ACT, generator=g) * 2 - 1,
            "is_demo": torch.arange(N) >= N - N_DEMO,
            "next": {
                "observation": torch.randn(N, OBS, generator=g),
                "reward": -torch.ones(N, 1),
                "done": torch.zeros(N, 1, dtype=torch.bool),
                "terminated": torch.zeros(N, 1, dtype=torch.bool),
            },
        },
        [N],
    )


def grads(module):
    return [None if p.grad is None else p.grad.clone() for p in module.parameters()]


def test_bc_term_matches_the_pure_function_and_moves_only_the_actor():
    actor, critic = networks()
    bc = QFilteredBCLoss(actor, critic)
    td = batch()
    out = bc(td)
    demo = td[td["is_demo"]]
    with torch.no_grad():
        pi = actor(demo.clone())["action"]
        q_demo = critic(demo.clone())["state_action_value"]
        q_pi = critic(demo.clone().set("action", pi))["state_action_value"]
    expected = q_filtered_bc(pi, demo["action"], q_demo, q_pi)
    for key in ("loss_bc", "bc_accept", "bc_error", "q_demo_minus_pi"):
        assert torch.allclose(out[key], expected[key], atol=1e-6), key
    assert 0 < out["bc_accept"] < 1, "the test batch should have accepted and rejected rows"
    assert out["demo_rows"] == N_DEMO and not out["bc_accept"].requires_grad
    out["loss_bc"].backward()
    assert any(g is not None and g.any() for g in grads(actor))
    assert all(g is None or not g.any() for g in grads(critic))
    td_after = batch()
    assert torch.equal(td_after["action"], td["action"]), "the loss must not overwrite the batch's actions"


def test_only_accepted_demo_rows_send_gradient():
    actor, critic = networks()
    td = batch()
    demo = td[td["is_demo"]]
    with torch.no_grad():
        pi = actor(demo.clone())["action"]
        accept = critic(demo.clone())["state_action_value"] > critic(demo.clone().set("action", pi))["state_action_value"]
    accept = accept.reshape(-1)
    QFilteredBCLoss(actor, critic)(td)["loss_bc"].backward()
    full = grads(actor)
    actor.zero_grad()
    # the same gradient from the accepted rows alone, by hand
    pi = actor(demo[accept].clone())["action"]
    ((pi - demo["action"][accept]).pow(2).sum() / N_DEMO).backward()
    for g, p in zip(full, actor.parameters()):
        assert torch.allclose(g, p.grad, atol=1e-6)


@pytest.mark.parametrize("base", ["ddpg", "td3"])
def test_composes_with_torchrl_losses(base):
    actor, critic = networks()
    if base == "ddpg":
        rl = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    else:
        rl = TD3Loss(actor, critic, action_spec=Bounded(-1.0, 1.0, shape=(ACT,)))
    bc = QFilteredBCLoss.from_loss_module(rl)
    td = batch()
    if base == "td3":
        # TD3's critics are new tensors: the filter must ask them (the min over the twins)
        demo = td[td["is_demo"]]
        qs = []
        for i in range(2):
            with rl.qvalue_network_params[i].to_module(critic):
                qs.append(critic(demo.clone())["state_action_value"])
        assert not torch.allclose(qs[0], qs[1])
        assert torch.allclose(bc._q(demo), torch.minimum(*qs))
        assert torch.allclose(QFilteredBCLoss.from_loss_module(rl, q_reduce="first")._q(demo), qs[0])
    out_rl, out_bc = rl(td.clone()), bc(td.clone())
    lambda_rl = 1e-3
    (lambda_rl * out_rl["loss_actor"] + out_rl["loss_qvalue" if base == "td3" else "loss_value"] + out_bc["loss_bc"]).backward()
    combined = grads(actor)
    # the actor's gradient is exactly lambda_rl * grad(RL actor loss) + grad(BC)
    actor.zero_grad()
    critic.zero_grad()
    (lambda_rl * rl(td.clone())["loss_actor"]).backward()
    rl_only = grads(actor)
    actor.zero_grad()
    critic.zero_grad()
    bc(td.clone())["loss_bc"].backward()
    bc_only = grads(actor)
    assert all(g is None or not g.any() for g in grads(critic))
    for c, r, b in zip(combined, rl_only, bc_only):
        assert torch.allclose(c, r + b, atol=1e-6)
    assert any(b.any() for b in bc_only)


def test_errors_are_clear():
    actor, critic = networks()
    td = batch()
    with pytest.raises(KeyError, match="no demo mask 'is_demo'"):
        QFilteredBCLoss(actor, critic)(td.exclude("is_demo"))
    with pytest.raises(ValueError, match="reduction"):
        QFilteredBCLoss(actor, critic, reduction="max")
    with pytest.raises(ValueError, match="lambda_bc"):
        QFilteredBCLoss(actor, critic, lambda_bc=-1.0)
    with pytest.raises(TypeError, match="neither value_network_params"):
        QFilteredBCLoss.from_loss_module(QFilteredBCLoss(actor, critic))
    assert set(QFilteredBCLoss(actor, critic).in_keys) == {"observation", "action", "is_demo"}
    assert len(list(QFilteredBCLoss.from_loss_module(DDPGLoss(actor, critic)).value_params.keys())) > 0


def test_the_q_filter_builds_no_graph():
    # the mask is detached: Q(s, a_demo) and Q(s, pi(s)) must be computed without a graph
    actor, critic = networks()
    outputs = []
    critic.register_forward_hook(lambda module, args, out: outputs.append(out.get("state_action_value")))
    out = QFilteredBCLoss(actor, critic)(batch())
    assert len(outputs) == 2 and not any(q.requires_grad for q in outputs)
    assert out["loss_bc"].requires_grad


def test_demo_row_count_follows_the_batch_dtype_and_device():
    actor, critic = networks()
    out = QFilteredBCLoss(actor.double(), critic.double())(batch().apply(lambda t: t.double() if t.is_floating_point() else t))
    assert out["demo_rows"].dtype == torch.float64 and out["demo_rows"] == N_DEMO


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_every_output_is_on_the_batch_device():
    actor, critic = networks()
    out = QFilteredBCLoss(actor.cuda(), critic.cuda())(batch().cuda())
    assert {v.device.type for v in out.values()} == {"cuda"} and out["demo_rows"] == N_DEMO
