"""Losses: goal-conditioned DDPG with the Q-filtered behaviour-cloning term."""

from torchrl_demo.objectives.bc import bc_loss, q_filter
from torchrl_demo.objectives.ddpg import GoalDDPGLoss

__all__ = ["GoalDDPGLoss", "bc_loss", "q_filter"]
