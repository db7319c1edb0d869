"""The attention actor of Nair et al. (2018) for stacking four or more blocks.

The paper, in one sentence: "The attention mechanism uses a 3 layer network with 128 hidden
units per layer to query the states and goals with one shared head. Once a state and goal is
extracted, we use a 5 layer network with 256 hidden units per layer after the attention
mechanism." Our reading (documented in docs/differences.md), with "an N layer network" read as N weight
layers, as for the MLPs ("4 layer networks with 256 hidden units": 3 x 256 hidden, then the output):

* a *slot* per block: its normalised state (15 entries of the stacking observation layout,
  :mod:`torchrl_demo.envs.stack_layout`) concatenated with its normalised goal (3 entries);
* the *query network* (2 x 128 hidden, ReLU, one scalar output: 3 layers, one shared head) scores each slot given
  the gripper state, ``e_i = q([gripper, slot_i])``, the same network for every slot;
* ``w = softmax_i(e_i)``: the attention over blocks; the *extracted* state and goal is the
  weighted sum of the slots, ``sum_i w_i slot_i`` (18 entries: "a state and goal is extracted");
* the *policy network* (4 x 256 hidden, ReLU, then the output: 5 layers) maps ``[gripper, extracted]`` to the action's
  pre-activation; :class:`~torchrl_demo.modules.GoalActor` adds ``tanh`` and the action scale.

So the actor is invariant to permuting the blocks' slots together with their goals (the query is
shared and the sum is symmetric), given the normalised inputs: the normaliser keeps statistics per
observation entry, i.e. per slot position, which is the one thing that tells slot positions apart.
The critic stays an MLP, as in the paper ("for the actor").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from torchrl_demo.envs.stack_layout import STACK_BLOCK_DIM, STACK_GRIPPER_DIM, stack_obs_dim
from torchrl_demo.modules.mlp import mlp

__all__ = ["ATTENTION_HIDDEN", "ATTENTION_QUERY_HIDDEN", "BlockAttentionNet"]

GOAL_DIM_PER_BLOCK = 3
# the paper's "3 layer network with 128 hidden units" and "5 layer network with 256 hidden units"
ATTENTION_QUERY_HIDDEN = (128, 128)
ATTENTION_HIDDEN = (256, 256, 256, 256)


class BlockAttentionNet(nn.Module):
    """``[norm(observation), norm(desired_goal)] -> action pre-activation`` through attention over blocks.

    Args:
        n_blocks: number of blocks ``N``; the input is ``10 + 15 N`` observation entries followed by
            ``3 N`` goal entries (the stacking layout), as :class:`GoalActor` concatenates them.
        action_dim: output size.

    Keyword Args:
        query_hidden: hidden widths of the query network (the paper's 3 layers: 2 x 128).
        hidden: hidden widths of the policy network after the attention (the paper's 5 layers: 4 x 256).

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import BlockAttentionNet
        >>> net = BlockAttentionNet(4, 4)  # 4 blocks: 70 observation + 12 goal entries, 4 actions
        >>> x = torch.zeros(3, 82)
        >>> net(x).shape, net.attention(x).shape  # actions, weights over the blocks
        (torch.Size([3, 4]), torch.Size([3, 4]))
    """

    def __init__(
        self,
        n_blocks: int,
        action_dim: int,
        *,
        query_hidden: Sequence[int] = ATTENTION_QUERY_HIDDEN,
        hidden: Sequence[int] = ATTENTION_HIDDEN,
    ):
        super().__init__()
        self.obs_dim = stack_obs_dim(n_blocks)  # validates n_blocks
        self.n_blocks = n_blocks
        self.slot_dim = STACK_BLOCK_DIM + GOAL_DIM_PER_BLOCK
        self.query = mlp(STACK_GRIPPER_DIM + self.slot_dim, 1, query_hidden)
        self.policy = mlp(STACK_GRIPPER_DIM + self.slot_dim, action_dim, hidden)
        self.in_dim = self.obs_dim + GOAL_DIM_PER_BLOCK * n_blocks

    def slots(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gripper [..., 10], slots [..., N, 18])`` of a normalised input ``[..., 10 + 18 N]``."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(
                f"BlockAttentionNet({self.n_blocks} blocks): expected {self.in_dim} input entries "
                f"(observation {self.obs_dim} + goal {GOAL_DIM_PER_BLOCK * self.n_blocks}), got {x.shape[-1]}."
            )
        gripper = x[..., :STACK_GRIPPER_DIM]
        blocks = x[..., STACK_GRIPPER_DIM : self.obs_dim].unflatten(-1, (self.n_blocks, STACK_BLOCK_DIM))
        goals = x[..., self.obs_dim :].unflatten(-1, (self.n_blocks, GOAL_DIM_PER_BLOCK))
        return gripper, torch.cat([blocks, goals], -1)

    def _weights(self, gripper: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        context = gripper.unsqueeze(-2).expand(*slots.shape[:-1], gripper.shape[-1])
        return torch.softmax(self.query(torch.cat([context, slots], -1)).squeeze(-1), -1)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """The attention weights over blocks, ``[..., N]`` (they sum to 1)."""
        return self._weights(*self.slots(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gripper, slots = self.slots(x)
        extracted = (self._weights(gripper, slots).unsqueeze(-1) * slots).sum(-2)
        return self.policy(torch.cat([gripper, extracted], -1))

    def extra_repr(self) -> str:
        return f"n_blocks={self.n_blocks}"
