"""Replay: hindsight relabelling, packed storage, demonstration sets and buffers."""

from torchrl_demo.data.demos import (
    IS_DEMO_KEY,
    DemoSetError,
    load_demo_set,
    make_demo_buffer,
    save_demo_set,
)
from torchrl_demo.data.her import HER_STRATEGIES, HERSampler, episode_bounds, her_goal_offsets
from torchrl_demo.data.mixing import DemoMixReplayBuffer
from torchrl_demo.data.storage import PackedTensorStorage
from torchrl_demo.data.transforms import NormalizerUpdate

__all__ = [
    "DemoMixReplayBuffer",
    "DemoSetError",
    "HERSampler",
    "HER_STRATEGIES",
    "IS_DEMO_KEY",
    "NormalizerUpdate",
    "PackedTensorStorage",
    "episode_bounds",
    "her_goal_offsets",
    "load_demo_set",
    "make_demo_buffer",
    "save_demo_set",
]
