"""Replay: hindsight relabelling, packed storage, demonstration sets and buffers."""

from torchrl_demo.data.her import HER_STRATEGIES, HERSampler, episode_bounds, her_goal_offsets
from torchrl_demo.data.storage import PackedTensorStorage

__all__ = ["HERSampler", "HER_STRATEGIES", "PackedTensorStorage", "episode_bounds", "her_goal_offsets"]
