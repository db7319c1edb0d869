"""Losses."""

from torchrl_demo.objectives.ddpg import GoalDDPGLoss

__all__ = ["GoalDDPGLoss"]
