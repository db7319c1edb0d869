"""Critic target clipping that follows the reward range, for our loss and for TorchRL's TD(0)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.value import TD0Estimator

__all__ = ["ClippedTD0Estimator", "value_bounds"]


def value_bounds(reward_range: tuple[float, float], gamma: float) -> tuple[float, float]:
    """The interval every discounted return ``sum_k gamma^k r_{t+k}`` lies in, for rewards in
    ``reward_range = (r_min, r_max)``: ``[r_min / (1 - gamma), r_max / (1 - gamma)]``.

    Sparse Fetch rewards ``(-1, 0)`` with ``gamma = 0.98`` give baselines' ``[-50, 0]``; a
    ``{0, 1}`` reward gives ``[0, 50]``; the stacking step reward ``(-1, N - 1)`` gives
    ``[-50, 50 (N - 1)]``. An episode may end (terminate) after a single reward, so a bound of the
    same sign as its reward is widened to that reward (``min(r_min, r_min / (1 - gamma))``,
    ``max(r_max, r_max / (1 - gamma))``); it changes nothing when ``r_min <= 0 <= r_max``.

    Args:
        reward_range: ``(r_min, r_max)``, finite, ``r_min <= r_max`` (a reward function's ``reward_range``).
        gamma: the discount, in ``(0, 1)``.

    Returns:
        ``(lo, hi)`` as floats.

    Examples:
        >>> from torchrl_demo.objectives import value_bounds
        >>> [round(b, 6) for b in value_bounds((-1.0, 0.0), 0.98)]  # sparse Fetch rewards: baselines' clip
        [-50.0, 0.0]
    """
    try:
        r_min, r_max = (float(r) for r in reward_range)
    except (TypeError, ValueError):
        raise ValueError(f"value_bounds: reward_range must be a pair (r_min, r_max), got {reward_range!r}.") from None
    if not (math.isfinite(r_min) and math.isfinite(r_max)) or r_min > r_max:
        raise ValueError(f"value_bounds: reward_range must be finite with r_min <= r_max, got {reward_range!r}.")
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"value_bounds: gamma must be in (0, 1), got {gamma!r}.")
    horizon = 1.0 / (1.0 - gamma)
    return min(r_min, r_min * horizon), max(r_max, r_max * horizon)


def check_target_range(target_range, owner: str) -> tuple[float, float] | None:
    """``(lo, hi)`` as floats, or None; a clear error for anything else."""
    if target_range is None:
        return None
    try:
        lo, hi = (float(v) for v in target_range)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: target_range must be a pair (lo, hi) or None, got {target_range!r}.") from None
    if not lo <= hi:
        raise ValueError(f"{owner}: target_range must have lo <= hi, got {target_range!r}.")
    return lo, hi


class ClippedTD0Estimator(TD0Estimator):
    """TorchRL's TD(0) target ``y = r_t + gamma * (1 - terminated) * Q'(s_{t+1}, pi'(s_{t+1}))``,
    clipped to ``target_range = (lo, hi)`` (baselines ``her``: ``[-1/(1-gamma), 0]``; in general
    :func:`value_bounds` of the reward range).

    A drop-in estimator for TorchRL's ``DDPGLoss`` (and ``TD3Loss``, which calls
    ``value_estimate`` with its own next values): its value key defaults to DDPG's
    ``"state_action_value"`` (TorchRL's ``TD0Estimator`` defaults to ``"state_value"``), so::

        ddpg.make_value_estimator(ClippedTD0Estimator, gamma=0.98, value_network=ddpg.actor_critic,
                                  target_range=value_bounds(reward_fn.reward_range, 0.98))

    (``TD3Loss`` computes the next values itself: pass ``value_network=None`` there.)

    Keyword Args:
        target_range: ``(lo, hi)``; required (use TorchRL's ``TD0Estimator`` for no clipping).
        gamma, value_network, ...: as TorchRL's :class:`~torchrl.objectives.value.TD0Estimator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_demo.objectives import ClippedTD0Estimator
        >>> est = ClippedTD0Estimator(gamma=0.98, value_network=None, target_range=(-50.0, 0.0))
        >>> td = TensorDict({"next": {"reward": -torch.ones(2, 1), "done": torch.zeros(2, 1, dtype=torch.bool),
        ...                           "terminated": torch.zeros(2, 1, dtype=torch.bool)}}, batch_size=[2])
        >>> est.value_estimate(td, next_value=torch.tensor([[-60.0], [10.0]]))  # -59.8 and 8.8, clipped
        tensor([[-50.],
                [  0.]])
    """

    @dataclass
    class _AcceptedKeys(TD0Estimator._AcceptedKeys):
        """TD0Estimator's keys, with the value read from ``"state_action_value"`` (a Q-function)."""

        value: NestedKey = "state_action_value"

    default_keys = _AcceptedKeys

    def __init__(self, *, target_range: tuple[float, float], **kwargs):
        bounds = check_target_range(target_range, "ClippedTD0Estimator")
        if bounds is None:
            raise ValueError("ClippedTD0Estimator: target_range is required; use TorchRL's TD0Estimator to not clip.")
        super().__init__(**kwargs)
        self.target_range = bounds

    def value_estimate(self, tensordict: TensorDictBase, target_params=None, next_value=None, **kwargs) -> torch.Tensor:
        target = super().value_estimate(tensordict, target_params=target_params, next_value=next_value, **kwargs)
        return target.clamp(*self.target_range)
