"""Test helpers that need no simulator."""

from torchrl_demo.testing.mock_env import PointGoalEnv

__all__ = ["PointGoalEnv"]
