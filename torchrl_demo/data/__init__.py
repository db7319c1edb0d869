"""Replay: hindsight relabelling."""

from torchrl_demo.data.her import HER_STRATEGIES, HERSampler, episode_bounds, her_goal_offsets

__all__ = ["HERSampler", "HER_STRATEGIES", "episode_bounds", "her_goal_offsets"]
