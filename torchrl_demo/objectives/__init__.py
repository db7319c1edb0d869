"""Losses: goal-conditioned DDPG, and the Q-filtered behaviour-cloning term (also for TorchRL's DDPGLoss/TD3Loss)."""

from torchrl_demo.objectives.bc import QFilteredBCLoss, bc_loss, q_filter, q_filtered_bc
from torchrl_demo.objectives.ddpg import GoalDDPGLoss

__all__ = ["GoalDDPGLoss", "QFilteredBCLoss", "bc_loss", "q_filter", "q_filtered_bc"]
