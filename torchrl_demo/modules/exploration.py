"""Exploration for DDPG+HER: a random action with probability ``random_eps``, else bounded noise."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["GoalExploration", "NOISE_TYPES"]

NOISE_TYPES = ("gaussian", "uniform")


class GoalExploration(TensorDictModuleBase):
    """Adds exploration to the action written by a deterministic policy.

    With ``noise="gaussian"`` (baselines): ``a += noise_scale * max_u * N(0, 1)``; with
    ``noise="uniform"`` (the paper): ``a += U(-noise_scale, noise_scale) * max_u``. The result is
    clipped to ``[low, high]``; then each row is replaced, with probability ``random_eps``, by an
    action drawn uniformly in ``[low, high]``. ``max_u`` is the half-range of each action dimension.

    Active only under ``ExplorationType.RANDOM`` (or outside any ``set_exploration_type`` context),
    as TorchRL's own exploration modules; under ``DETERMINISTIC`` it passes actions through.

    Args:
        action_low, action_high: action bounds (``env.action_spec.space.low/high``).

    Keyword Args:
        noise: ``"gaussian"`` or ``"uniform"``.
        noise_scale: std (gaussian) or half-width (uniform) as a fraction of ``max_u``.
        random_eps: probability of a uniformly random action.
        action_key: the action entry.
        generator: the ``torch.Generator`` of the noise and random actions (a run's own stream,
            :meth:`~torchrl_demo.trainers.SeedTree.generator`); None: torch's global generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_demo.modules import GoalExploration
        >>> explore = GoalExploration(-torch.ones(2), torch.ones(2), noise="uniform", noise_scale=0.1, random_eps=0.0)
        >>> explore(TensorDict(action=torch.zeros(1000, 2))).get("action").abs().max() <= 0.1
        tensor(True)
    """

    def __init__(
        self,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        *,
        noise: str = "gaussian",
        noise_scale: float = 0.2,
        random_eps: float = 0.3,
        action_key: NestedKey = "action",
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if noise not in NOISE_TYPES:
            raise ValueError(f"GoalExploration: noise must be one of {NOISE_TYPES}, got {noise!r}.")
        if not 0.0 <= random_eps <= 1.0:
            raise ValueError(f"GoalExploration: random_eps must be in [0, 1], got {random_eps!r}.")
        if noise_scale < 0:
            raise ValueError(f"GoalExploration: noise_scale must be >= 0, got {noise_scale!r}.")
        self.noise, self.noise_scale, self.random_eps = noise, float(noise_scale), float(random_eps)
        self.action_key = action_key
        self.generator = generator
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def __getstate__(self):
        # The generator travels as its state in plain bytes: a worker process (TorchRL's multiprocess
        # collectors, spawn) continues the same stream. Pickled as a torch.Generator, its state tensor goes
        # through torch's shared-memory file descriptors, which fail on some machines ("unable to resize
        # file ... Invalid argument") and kill the worker at start.
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__
        state = dict(state)
        g = state.get("generator")
        if g is not None:
            state["generator"] = ("torch.Generator", str(g.device), g.get_state().numpy().tobytes())
        return state

    def __setstate__(self, state):
        g = state.get("generator")
        if isinstance(g, tuple) and g and g[0] == "torch.Generator":
            generator = torch.Generator(device=g[1])
            generator.set_state(torch.frombuffer(bytearray(g[2]), dtype=torch.uint8))
            state = {**state, "generator": generator}
        super().__setstate__(state)

    def explore(self, action: torch.Tensor) -> torch.Tensor:
        half = (self.high - self.low) / 2
        shape, g = action.shape, self.generator
        # draws on the generator's device (a CPU generator with CUDA actions), then moved to the action's
        dev = g.device if g is not None else action.device

        def rand(size):
            return torch.rand(size, device=dev, generator=g).to(action)

        if self.noise == "gaussian":
            noise = torch.randn(shape, device=dev, generator=g).to(action) * self.noise_scale
        else:
            noise = (rand(shape) * 2 - 1) * self.noise_scale
        action = torch.maximum(torch.minimum(action + noise * half, self.high), self.low)
        random_action = self.low + rand(shape) * (self.high - self.low)
        pick = rand(shape[:-1] + (1,)) < self.random_eps
        return torch.where(pick, random_action, action)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() in (ExplorationType.RANDOM, None):
            tensordict.set(self.action_key, self.explore(tensordict.get(self.action_key)))
        return tensordict
