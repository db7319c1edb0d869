"""Environment factories, goal rewards, resets to demonstration states, and the stacking tasks' ids and
observation layout."""

from torchrl_demo.envs.curriculum import DEMO_SOURCE_KEY, ReverseCurriculum, curriculum_outcomes
from torchrl_demo.envs.demo_reset import DEMO_START_KEY, DemoStateReset, RestorableEnv
from torchrl_demo.envs.fetch import FETCH_TASKS, FetchEnv, fetch_reward_fn, make_fetch_env, max_episode_steps
from torchrl_demo.envs.rewards import SparseGoalReward, StackReward
from torchrl_demo.envs.stack_layout import (
    MAX_STACK_BLOCKS,
    STACK_BLOCK_DIM,
    STACK_BLOCK_NAMES,
    STACK_GRIPPER_DIM,
    STACK_REWARD_TYPES,
    STACK_TASKS,
    parse_stack_task,
    split_stack_goal,
    split_stack_observation,
    stack_block_offset,
    stack_n_blocks,
    stack_obs_dim,
    stack_task_id,
)

__all__ = [
    "DEMO_SOURCE_KEY",
    "DEMO_START_KEY",
    "DemoStateReset",
    "RestorableEnv",
    "ReverseCurriculum",
    "curriculum_outcomes",
    "FETCH_TASKS",
    "MAX_STACK_BLOCKS",
    "STACK_BLOCK_DIM",
    "STACK_BLOCK_NAMES",
    "STACK_GRIPPER_DIM",
    "STACK_REWARD_TYPES",
    "STACK_TASKS",
    "FetchEnv",
    "SparseGoalReward",
    "StackReward",
    "fetch_reward_fn",
    "make_fetch_env",
    "max_episode_steps",
    "parse_stack_task",
    "split_stack_goal",
    "split_stack_observation",
    "stack_block_offset",
    "stack_n_blocks",
    "stack_obs_dim",
    "stack_task_id",
]
