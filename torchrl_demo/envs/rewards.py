"""Goal-conditioned reward functions in torch.

The Fetch tasks of gymnasium-robotics use a sparse reward
``r = -(||achieved_goal - desired_goal|| > threshold)`` (``0`` within the threshold, ``-1``
otherwise). HER recomputes it for relabelled goals, so it must be available outside the
simulator, vectorised, and picklable (it travels to collector / env worker processes).
"""

from __future__ import annotations

import torch

__all__ = ["SparseGoalReward"]


class SparseGoalReward:
    """Sparse distance reward, identical to ``FetchEnv.compute_reward`` (``reward_type="sparse"``).

    Args:
        distance_threshold: success radius in goal units (metres on Fetch; 0.05 there).

    Called as ``reward_fn(achieved_goal, desired_goal)`` on tensors of shape ``[..., goal_dim]``,
    it returns a float tensor of shape ``[...]``: ``0.0`` where the distance is at most the
    threshold, ``-1.0`` otherwise (the same shape and values as ``env.unwrapped.compute_reward``).

    ``reward_range = (-1.0, 0.0)``: the smallest and largest reward it can return; losses derive
    their target clipping from it (``[r_min / (1 - gamma), r_max / (1 - gamma)]``).
    """

    reward_range: tuple[float, float] = (-1.0, 0.0)

    def __init__(self, distance_threshold: float = 0.05):
        if not distance_threshold > 0:
            raise ValueError(f"SparseGoalReward: distance_threshold must be > 0, got {distance_threshold!r}.")
        self.distance_threshold = float(distance_threshold)

    def __call__(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        if achieved_goal.shape != desired_goal.shape:
            raise ValueError(
                "SparseGoalReward: achieved_goal and desired_goal must have the same shape, got "
                f"{tuple(achieved_goal.shape)} and {tuple(desired_goal.shape)}."
            )
        d = torch.linalg.vector_norm(achieved_goal - desired_goal, dim=-1)
        return -(d > self.distance_threshold).to(torch.float32)

    def success(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        """``1.0`` where the goal is reached (Fetch's ``is_success``), else ``0.0``."""
        return self(achieved_goal, desired_goal) + 1.0

    def __repr__(self) -> str:
        return f"{type(self).__name__}(distance_threshold={self.distance_threshold})"
