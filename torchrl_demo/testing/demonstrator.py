"""A scripted demonstrator for :class:`~torchrl_demo.testing.PointGoalEnv` and a seeded demo collector."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_demo.data.demos import REQUIRED_KEYS
from torchrl_demo.testing.mock_env import PointGoalEnv

__all__ = ["PointGoalDemonstrator", "collect_point_demos"]


class PointGoalDemonstrator(TensorDictModuleBase):
    """The scripted expert of a :class:`PointGoalEnv`: straight at the goal, as fast as allowed.

    ``a_t = clip((g - p_t) / step_size, -1, 1)`` with ``p_t`` the position (``achieved_goal`` of
    ``s_t``) and ``g`` the ``desired_goal``. Each axis moves at most ``step_size`` per step, so it
    lands exactly on the goal within ``2 / step_size`` steps and stays there (action 0): with
    ``max_steps >= 2 / step_size`` every episode ends on the goal.

    With ``noise_scale > 0`` each action gets ``N(0, noise_scale^2)`` noise (then clipped to
    ``[-1, 1]``) drawn from the demonstrator's own generator, seeded by ``seed``: the same seed
    gives the same actions for the same states, whatever else draws from torch's global generator.

    Args:
        step_size: the env's ``step_size``.

    Keyword Args:
        noise_scale: std of the action noise (0: the exact expert).
        seed: seed of the noise generator.

    Examples:
        >>> from torchrl_demo.testing import PointGoalDemonstrator, PointGoalEnv
        >>> env = PointGoalEnv(num_envs=3, max_steps=10, step_size=0.2)
        >>> episodes = env.rollout(10, PointGoalDemonstrator(0.2), break_when_any_done=False)
        >>> episodes["next", "is_success"][:, -1]
        tensor([1., 1., 1.])
    """

    def __init__(self, step_size: float, *, noise_scale: float = 0.0, seed: int = 0):
        super().__init__()
        if not step_size > 0:
            raise ValueError(f"PointGoalDemonstrator: step_size must be > 0, got {step_size!r}.")
        if not noise_scale >= 0:
            raise ValueError(f"PointGoalDemonstrator: noise_scale must be >= 0, got {noise_scale!r}.")
        self.step_size, self.noise_scale = float(step_size), float(noise_scale)
        self.in_keys = ["achieved_goal", "desired_goal"]
        self.out_keys = ["action"]
        self._gen = torch.Generator().manual_seed(int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = (tensordict.get("desired_goal") - tensordict.get("achieved_goal")) / self.step_size
        if self.noise_scale > 0:
            action = action + self.noise_scale * torch.randn(action.shape, generator=self._gen).to(action)
        tensordict.set("action", action.clamp(-1.0, 1.0))
        return tensordict


@torch.no_grad()
def collect_point_demos(env: PointGoalEnv, *, seed: int, noise_scale: float = 0.0, with_states: bool = False) -> TensorDictBase:
    """One demonstrator episode per copy of ``env``: ``[env.batch_size[0], env.max_steps]``.

    ``env`` is seeded with ``seed`` (start positions and goals), the demonstrator's noise with
    ``seed + 1``, so a seed always gives the same demo set. It holds exactly the entries of the
    demo-set format (:data:`torchrl_demo.data.demos.REQUIRED_KEYS`), so it goes to
    :func:`~torchrl_demo.data.demos.make_demo_buffer` or
    :func:`~torchrl_demo.data.demos.save_demo_set` as it is; with ``with_states``, also the states
    to restore (``sim_state`` / ``sim_goal``, and under ``"next"``: the env's state is the position, float64),
    for :class:`~torchrl_demo.envs.DemoStateReset`.

    Args:
        env: the :class:`PointGoalEnv` to collect on (its batch size is the number of episodes).

    Keyword Args:
        seed: seeds the env and, with ``seed + 1``, the demonstrator's noise.
        noise_scale: the demonstrator's action noise (:class:`PointGoalDemonstrator`).
        with_states: also the states to restore.

    Returns:
        The episodes, ``[num_envs, max_steps]``.

    Examples:
        >>> from torchrl_demo.testing import PointGoalEnv, collect_point_demos
        >>> collect_point_demos(PointGoalEnv(num_envs=4), seed=0, with_states=True)["sim_state"].shape
        torch.Size([4, 10, 2])
    """
    if not isinstance(env, PointGoalEnv):
        raise TypeError(f"collect_point_demos: env must be a PointGoalEnv, got {type(env).__name__}.")
    env.set_seed(seed)
    expert = PointGoalDemonstrator(env.step_size, noise_scale=noise_scale, seed=seed + 1)
    rollout = env.rollout(env.max_steps, expert, break_when_any_done=False)
    episodes = rollout.select(*REQUIRED_KEYS)
    if with_states:  # the demo-set format's restore entries: state and goal before and after each step
        episodes.set("is_success", rollout.get("is_success"))
        for prefix in ((), ("next",)):
            episodes.set((*prefix, "sim_state"), rollout.get((*prefix, "achieved_goal")).double())
            episodes.set((*prefix, "sim_goal"), rollout.get((*prefix, "desired_goal")).double())
    return episodes
