"""Environment factories and goal rewards."""

from torchrl_demo.envs.fetch import FETCH_TASKS, FetchEnv, fetch_reward_fn, make_fetch_env
from torchrl_demo.envs.rewards import SparseGoalReward

__all__ = ["FETCH_TASKS", "FetchEnv", "SparseGoalReward", "fetch_reward_fn", "make_fetch_env"]
