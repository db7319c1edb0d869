"""Losses: goal-conditioned DDPG, the Q-filtered behaviour-cloning term, and the pieces that make
TorchRL's own DDPGLoss the same method (target clipping, action penalty, weighted combination)."""

from torchrl_demo.objectives.bc import QFilteredBCLoss, bc_loss, q_filter, q_filtered_bc
from torchrl_demo.objectives.composition import ActionL2Loss, CombinedLoss, tie_target_buffers, torchrl_method_loss
from torchrl_demo.objectives.ddpg import GoalDDPGLoss
from torchrl_demo.objectives.targets import ClippedTD0Estimator, value_bounds

__all__ = [
    "torchrl_method_loss",
    "ActionL2Loss",
    "ClippedTD0Estimator",
    "CombinedLoss",
    "GoalDDPGLoss",
    "QFilteredBCLoss",
    "bc_loss",
    "q_filter",
    "q_filtered_bc",
    "tie_target_buffers",
    "value_bounds",
]
