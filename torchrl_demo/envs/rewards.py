"""Goal-conditioned reward functions in torch.

The Fetch tasks of gymnasium-robotics use a sparse reward
``r = -(||achieved_goal - desired_goal|| > threshold)`` (``0`` within the threshold, ``-1``
otherwise); the stacking tasks (``FetchStack{N}``) reward blocks at their tower goals
(:class:`StackReward`). HER recomputes rewards for relabelled goals, so they must be available
outside the simulator, vectorised, and picklable (they travel to collector / env worker
processes). Each has ``reward_range = (r_min, r_max)``, from which losses derive their target
clipping.
"""

from __future__ import annotations

import torch

from torchrl_demo.envs.stack_layout import MAX_STACK_BLOCKS, STACK_REWARD_TYPES, split_stack_goal

__all__ = ["SparseGoalReward", "StackReward"]


class SparseGoalReward:
    """Sparse distance reward, identical to ``FetchEnv.compute_reward`` (``reward_type="sparse"``).

    Args:
        distance_threshold: success radius in goal units (metres on Fetch; 0.05 there).

    Called as ``reward_fn(achieved_goal, desired_goal)`` on tensors of shape ``[..., goal_dim]``,
    it returns a float tensor of shape ``[...]``: ``0.0`` where the distance is at most the
    threshold, ``-1.0`` otherwise (the same shape and values as ``env.unwrapped.compute_reward``).

    ``reward_range = (-1.0, 0.0)``: the smallest and largest reward it can return; losses derive
    their target clipping from it (``[r_min / (1 - gamma), r_max / (1 - gamma)]``).

    Examples:
        >>> import torch
        >>> from torchrl_demo.envs import SparseGoalReward
        >>> SparseGoalReward(0.05)(torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]), torch.zeros(2, 3))
        tensor([-0., -1.])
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


class StackReward:
    """The reward of ``FetchStack{N}`` (identical to its ``compute_reward``), in torch.

    Args:
        n_blocks: number of blocks ``N`` (1..6); goals are ``[..., 3 N]``, block A first.
        threshold: per-block success radius ``delta`` (5 cm).
        kind: ``"sparse"``: ``r = min_k 1[||x_k - g_k|| < delta]`` in {0, 1};
            ``"step"``: ``r = -1 + sum_k 1[||x_k - g_k|| < delta]`` in {-1, ..., N - 1}.

    Called as ``reward_fn(achieved_goal, desired_goal)`` on ``[..., 3 N]`` tensors, it returns a
    float32 tensor ``[...]``. ``reward_range`` is ``(0.0, 1.0)`` (sparse) or ``(-1.0, N - 1.0)``
    (step). Note the strict ``<`` (Fetch's ``is_success``), where :class:`SparseGoalReward`
    counts a distance equal to the threshold as reached (Fetch's ``compute_reward``).

    Examples:
        >>> import torch
        >>> from torchrl_demo.envs import StackReward
        >>> goal = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.1])  # a tower of A, B, C
        >>> achieved = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.2, 0.0, 0.0])  # C still on the table
        >>> StackReward(3)(achieved, goal), StackReward(3, kind="step")(achieved, goal)
        (tensor(0.), tensor(1.))
    """

    def __init__(self, n_blocks: int, threshold: float = 0.05, kind: str = "sparse"):
        if isinstance(n_blocks, bool) or not isinstance(n_blocks, int) or not 1 <= n_blocks <= MAX_STACK_BLOCKS:
            raise ValueError(f"StackReward: n_blocks must be an int in 1..{MAX_STACK_BLOCKS}, got {n_blocks!r}.")
        if not threshold > 0:
            raise ValueError(f"StackReward: threshold must be > 0, got {threshold!r}.")
        if kind not in STACK_REWARD_TYPES:
            raise ValueError(f"StackReward: kind must be one of {STACK_REWARD_TYPES}, got {kind!r}.")
        self.n_blocks = n_blocks
        self.threshold = float(threshold)
        self.kind = kind
        self.reward_range: tuple[float, float] = (0.0, 1.0) if kind == "sparse" else (-1.0, n_blocks - 1.0)

    def within(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        """``[..., N]`` bool: block ``k`` is closer than the threshold to its goal."""
        n3 = 3 * self.n_blocks
        if achieved_goal.shape != desired_goal.shape or achieved_goal.shape[-1:] != (n3,):
            raise ValueError(
                f"StackReward({self.n_blocks} blocks): achieved_goal and desired_goal must both have shape "
                f"[..., {n3}], got {tuple(achieved_goal.shape)} and {tuple(desired_goal.shape)}."
            )
        diff = split_stack_goal(achieved_goal - desired_goal, self.n_blocks)
        return torch.linalg.vector_norm(diff, dim=-1) < self.threshold

    def __call__(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        within = self.within(achieved_goal, desired_goal)
        if self.kind == "sparse":
            return within.all(dim=-1).to(torch.float32)
        return within.sum(dim=-1).to(torch.float32) - 1.0

    def success(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        """``1.0`` where every block is at its goal (the env's ``is_success``), else ``0.0``."""
        return self.within(achieved_goal, desired_goal).all(dim=-1).to(torch.float32)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_blocks={self.n_blocks}, threshold={self.threshold}, kind={self.kind!r})"
