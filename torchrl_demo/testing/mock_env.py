"""A tiny goal-conditioned env in pure torch, so fast tests need no MuJoCo."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_demo.envs.rewards import SparseGoalReward

__all__ = ["PointGoalEnv"]


class PointGoalEnv(EnvBase):
    """A point in ``[-1, 1]^dim`` moved by ``step_size * action``; the goal is a random point.

    Same entries and conventions as :class:`~torchrl_demo.envs.FetchEnv`: ``observation``
    (position, then time / max_steps), ``achieved_goal`` (position), ``desired_goal``,
    ``is_success``, sparse reward ``SparseGoalReward(threshold)`` and truncation (never
    termination) after ``max_steps``. Time indices as in TorchRL: the step from ``s_t`` with
    action ``a_t`` writes ``s_{t+1}`` and ``r_t = r(ag(s_{t+1}), g)`` under ``"next"``.

    Start positions and goals are uniform in ``[-1, 1]^dim``, drawn from the env's own
    generator (:meth:`set_seed`). It implements :class:`~torchrl_demo.envs.RestorableEnv` (its state is
    the point's position, ``dim`` float64 entries, as :func:`~torchrl_demo.testing.collect_point_demos`
    records it with ``with_states=True``), so :class:`~torchrl_demo.envs.DemoStateReset` works on it.
    Actions are clipped to ``[-1, 1]`` and detached: no gradient flows into the env's state, as with
    a simulator. Each axis moves at most ``step_size`` per step, so every goal can be reached when ``max_steps >= 2 / step_size``.

    Keyword Args:
        num_envs: copies (batch size ``[num_envs]``).
        dim: dimension of the point (and of the goals and actions); the observation has ``dim + 1`` entries.
        max_steps: the episode length (truncation).
        step_size: how far an action of 1 moves the point along an axis.
        threshold: success radius (:class:`~torchrl_demo.envs.SparseGoalReward`).
        device: the env's device.

    Examples:
        >>> from torchrl_demo.testing import PointGoalEnv
        >>> env = PointGoalEnv(num_envs=2, max_steps=10)
        >>> episodes = env.rollout(10, break_when_any_done=False)  # random actions
        >>> episodes["next", "observation"].shape, bool(episodes["next", "truncated"][:, -1].all())
        (torch.Size([2, 10, 3]), True)
    """

    task = "PointGoal"  # the task name of its demo sets (DemoStateReset checks it)

    def __init__(
        self,
        *,
        num_envs: int = 1,
        dim: int = 2,
        max_steps: int = 10,
        step_size: float = 0.2,
        threshold: float = 0.1,
        device: str = "cpu",
    ):
        for name, value in (("num_envs", num_envs), ("dim", dim), ("max_steps", max_steps)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"PointGoalEnv: {name} must be an int >= 1, got {value!r}.")
        if not step_size > 0:
            raise ValueError(f"PointGoalEnv: step_size must be > 0, got {step_size!r}.")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.dim, self.max_steps, self.step_size = dim, max_steps, float(step_size)
        self.reward_fn = SparseGoalReward(threshold)
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, dim + 1)),
            achieved_goal=Unbounded(shape=(*bs, dim)),
            desired_goal=Unbounded(shape=(*bs, dim)),
            is_success=Unbounded(shape=bs),
            shape=bs,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, dim))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        flag = lambda: Categorical(2, shape=(*bs, 1), dtype=torch.bool)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=bs)
        self._pos = torch.zeros(*bs, dim)
        self._goal = torch.zeros(*bs, dim)
        self._t = torch.zeros(*bs, dtype=torch.long)
        self._gen = torch.Generator().manual_seed(0)

    def _obs(self) -> dict:
        obs = torch.cat([self._pos, (self._t.float() / self.max_steps).unsqueeze(-1)], -1)
        success = self.reward_fn.success(self._pos, self._goal)
        return {"observation": obs, "achieved_goal": self._pos.clone(), "desired_goal": self._goal.clone(), "is_success": success}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        mask = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n, -1).any(-1)
        k = int(mask.sum())
        self._pos[mask] = torch.rand(k, self.dim, generator=self._gen) * 2 - 1
        self._goal[mask] = torch.rand(k, self.dim, generator=self._gen) * 2 - 1
        self._t[mask] = 0
        false = torch.zeros(n, 1, dtype=torch.bool)
        done = {"done": false, "terminated": false.clone(), "truncated": false.clone()}
        return TensorDict({**self._obs(), **done}, self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # a simulator's state carries no gradient: a policy run outside no_grad must not put the
        # env (and through it the replay buffer's storage) into its autograd graph
        action = tensordict.get("action").detach().clamp(-1, 1)
        self._pos = (self._pos + self.step_size * action).clamp(-1, 1)
        self._t = self._t + 1
        obs = self._obs()
        reward = self.reward_fn(self._pos, self._goal).unsqueeze(-1)
        truncated = (self._t >= self.max_steps).unsqueeze(-1)
        terminated = torch.zeros_like(truncated)
        return TensorDict(
            {**obs, "reward": reward, "done": truncated.clone(), "terminated": terminated, "truncated": truncated},
            self.batch_size,
        )

    def restore_copies(self, copies, states, goals) -> None:
        """Puts copy ``copies[j]`` at position ``states[j]`` with goal ``goals[j]`` (its step count stays as
        the reset left it)."""
        for i, state, goal in zip(copies, states, goals, strict=True):
            self._pos[i] = torch.as_tensor(state, dtype=self._pos.dtype)
            self._goal[i] = torch.as_tensor(goal, dtype=self._goal.dtype)

    def current_observation(self) -> TensorDictBase:
        """``observation``, ``achieved_goal``, ``desired_goal``, ``is_success`` of every copy, now."""
        return TensorDict(self._obs(), self.batch_size)

    def check_restorable(self, task: str, state_size: int, goal_dim: int) -> None:
        """Raises ``ValueError`` unless the states are positions of this env's ``dim`` recorded on a PointGoal task."""
        if task != self.task:
            raise ValueError(f"DemoStateReset: the demonstrations are of {task!r}, the env runs {self.task!r}.")
        if state_size != self.dim or goal_dim != self.dim:
            raise ValueError(
                f"DemoStateReset: the recorded states have {state_size} entries and the goals {goal_dim}, this "
                f"PointGoalEnv's have {self.dim}."
            )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._gen.manual_seed(seed)
