"""Exploration for DDPG+HER: a random action with probability ``random_eps`` (constant, or annealed over env
steps), else bounded noise."""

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

    With ``random_eps_end`` the probability is annealed, as TorchRL's ``AdditiveGaussianModule`` anneals
    its sigma: :meth:`step` counts env steps, and ``random_eps`` goes linearly from its initial value to
    ``random_eps_end`` over ``annealing_num_steps`` of them, then stays there. The current value is a buffer
    (``eps``): a collector's weight sync sends it to its workers with the policy's weights.

    Args:
        action_low, action_high: action bounds (``env.action_spec.space.low/high``).

    Keyword Args:
        noise: ``"gaussian"`` or ``"uniform"``.
        noise_scale: std (gaussian) or half-width (uniform) as a fraction of ``max_u``.
        random_eps: probability of a uniformly random action (at the start, with ``random_eps_end``).
        random_eps_end: the probability after ``annealing_num_steps`` env steps (None: constant).
        annealing_num_steps: env steps of the linear annealing (>= 1 with ``random_eps_end``).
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
        random_eps_end: float | None = None,
        annealing_num_steps: int = 0,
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
        if random_eps_end is not None and not (0.0 <= random_eps_end <= 1.0 and annealing_num_steps >= 1):
            raise ValueError(
                f"GoalExploration: random_eps_end must be in [0, 1] with annealing_num_steps >= 1, got "
                f"{random_eps_end!r} and {annealing_num_steps!r}."
            )
        self.noise, self.noise_scale = noise, float(noise_scale)
        self.random_eps_init = float(random_eps)
        self.random_eps_end = None if random_eps_end is None else float(random_eps_end)
        self.annealing_num_steps = int(annealing_num_steps)
        self.register_buffer("eps", torch.tensor(float(random_eps), dtype=torch.float64))
        self.frames = 0
        self.action_key = action_key
        self.generator = generator
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    @property
    def random_eps(self) -> float:
        """The current probability of a random action."""
        return float(self.eps)

    def step(self, frames: int = 1) -> None:
        """Counts ``frames`` more env steps and sets ``random_eps`` where the annealing has got to (nothing
        without ``random_eps_end``). A resumed run calls it once with the env steps it had done."""
        self.frames += int(frames)
        if self.random_eps_end is None:
            return
        done = min(self.frames / self.annealing_num_steps, 1.0)
        self.eps.fill_(self.random_eps_init + (self.random_eps_end - self.random_eps_init) * done)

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
        pick = rand(shape[:-1] + (1,)) < self.eps.to(action.device)
        return torch.where(pick, random_action, action)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() in (ExplorationType.RANDOM, None):
            tensordict.set(self.action_key, self.explore(tensordict.get(self.action_key)))
        return tensordict
