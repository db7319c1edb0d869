"""The attention actor: permutation invariance over (block, goal) slots, and it learns to attend."""

import pytest
import torch

from torchrl_demo.modules.attention import BlockAttentionNet


def random_input(n_blocks: int, batch: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randn(batch, 10 + 15 * n_blocks + 3 * n_blocks, generator=generator)


def permute_blocks(x: torch.Tensor, n_blocks: int, perm: torch.Tensor, goals: bool = True) -> torch.Tensor:
    obs_dim = 10 + 15 * n_blocks
    gripper = x[:, :10]
    blocks = x[:, 10:obs_dim].unflatten(-1, (n_blocks, 15))[:, perm]
    goal = x[:, obs_dim:].unflatten(-1, (n_blocks, 3))
    goal = goal[:, perm] if goals else goal
    return torch.cat([gripper, blocks.flatten(1), goal.flatten(1)], -1)


@pytest.mark.parametrize("n_blocks", [4, 6])
def test_invariant_to_permuting_blocks_with_their_goals(n_blocks):
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    net = BlockAttentionNet(n_blocks, 4)
    x = random_input(n_blocks, 32, g)
    perm = torch.randperm(n_blocks, generator=g)
    assert not torch.equal(perm, torch.arange(n_blocks))
    out = net(x)
    assert out.shape == (32, 4)
    # equal up to float32 rounding of the sum over slots (seen: 1.5e-8; outputs vary by ~3e-3 at init)
    torch.testing.assert_close(net(permute_blocks(x, n_blocks, perm)), out, atol=1e-6, rtol=0)
    # a block's goal belongs to it: moving the blocks but not their goals is a different task
    # (seen: 1.5e-4 to 2e-4, a hundred times the rounding above)
    assert (net(permute_blocks(x, n_blocks, perm, goals=False)) - out).abs().max() > 2e-5
    # so is changing the gripper state
    y = x.clone()
    y[:, :10] += 1.0
    assert (net(y) - out).abs().max() > 2e-5
    w = net.attention(x)
    assert w.shape == (32, n_blocks) and torch.allclose(w.sum(-1), torch.ones(32))


def test_paper_sizes_and_bad_input():
    net = BlockAttentionNet(5, 4)
    widths = [m.out_features for m in net.query if isinstance(m, torch.nn.Linear)]
    assert widths == [128, 128, 1]  # a 3-layer network of 128, one shared head
    widths = [m.out_features for m in net.policy if isinstance(m, torch.nn.Linear)]
    assert widths == [256] * 4 + [4]  # a 5-layer network of 256
    with pytest.raises(ValueError, match=r"expected 100 input entries \(observation 85 \+ goal 15\), got 170"):
        net(torch.zeros(2, 170))
    with pytest.raises(ValueError, match="n_blocks must be an int in 1..6"):
        BlockAttentionNet(7, 4)


def test_learns_a_toy_assignment():
    """The target action is the position (relative to the gripper) of the one block whose goal is
    raised: the net must find that slot. After 600 Adam steps the error is a small fraction of
    the target's variance and the attention sits on the right block (seeded; seen: about 1 % and
    0.97 on seeds 0-4)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    n = 4
    net = BlockAttentionNet(n, 3, query_hidden=(64, 64, 64), hidden=(64, 64))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    def batch(size):
        x = random_input(n, size, g)
        which = torch.randint(n, (size,), generator=g)
        goals = x[:, 10 + 15 * n :].unflatten(-1, (n, 3))
        goals[..., 2] = -1.0
        goals[torch.arange(size), which, 2] = 1.0  # the raised goal marks the block to act on
        blocks = x[:, 10 : 10 + 15 * n].unflatten(-1, (n, 15))
        return x, blocks[torch.arange(size), which, 12:15], which

    for _ in range(600):
        x, target, _ = batch(256)
        loss = (net(x) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    x, target, which = batch(2000)
    with torch.no_grad():
        mse = (net(x) - target).pow(2).mean()
        focus = net.attention(x)[torch.arange(2000), which].mean()
    assert mse < 0.05 * target.var(), float(mse)
    assert focus > 0.9, float(focus)
