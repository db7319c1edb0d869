"""Test helpers that need no simulator: a small goal env and a scripted demonstrator for it."""

from torchrl_demo.testing.demonstrator import PointGoalDemonstrator, collect_point_demos
from torchrl_demo.testing.mock_env import PointGoalEnv

__all__ = ["PointGoalDemonstrator", "PointGoalEnv", "collect_point_demos"]
