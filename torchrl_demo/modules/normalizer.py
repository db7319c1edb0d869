"""Running mean / std normaliser that lives inside the networks (and their checkpoints)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RunningNormalizer"]


class RunningNormalizer(nn.Module):
    """``clip((clip(x, ±clip_input) - mean) / std, ±clip)`` with running statistics.

    As baselines' ``her/normalizer.py``: statistics are sums over every row passed to
    :meth:`update`, ``std = sqrt(max(eps^2, E[x^2] - E[x]^2))``. They are buffers, so they are
    saved in ``state_dict`` with the network that owns the normaliser; they change only through
    :meth:`update`, never through gradient steps.

    Args:
        size: feature dimension.

    Keyword Args:
        eps: lower bound on the std (baselines: 0.01).
        clip: range of the normalised output (baselines: 5).
        clip_input: inputs are clipped to ``±clip_input`` before use and before updates
            (baselines' ``clip_obs = 200``).

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import RunningNormalizer
        >>> norm = RunningNormalizer(2)
        >>> norm.update(torch.tensor([[1.0, 10.0], [3.0, 10.0]]))
        >>> norm(torch.tensor([[2.0, 10.0], [3.0, 11.0]]))  # second std floored at eps, output clipped to 5
        tensor([[0., 0.],
                [1., 5.]])
    """

    def __init__(self, size: int, *, eps: float = 0.01, clip: float = 5.0, clip_input: float = 200.0):
        super().__init__()
        if size < 1:
            raise ValueError(f"RunningNormalizer: size must be >= 1, got {size}.")
        self.size, self.eps, self.clip, self.clip_input = int(size), float(eps), float(clip), float(clip_input)
        self.register_buffer("sum", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("sumsq", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.size:
            raise ValueError(f"RunningNormalizer.update: expected last dim {self.size}, got shape {tuple(x.shape)}.")
        # the statistics' device, whatever the data's (e.g. CPU episodes for a learner on a GPU)
        x = x.reshape(-1, self.size).to(device=self.sum.device, dtype=torch.float64).clamp(-self.clip_input, self.clip_input)
        self.sum += x.sum(0)
        self.sumsq += x.square().sum(0)
        self.count += x.shape[0]
        mean = self.sum / self.count
        var = (self.sumsq / self.count - mean.square()).clamp_min(self.eps**2)
        self.mean.copy_(mean)
        self.std.copy_(var.sqrt())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(-self.clip_input, self.clip_input)
        return ((x - self.mean) / self.std).clamp(-self.clip, self.clip)

    def extra_repr(self) -> str:
        return f"size={self.size}, eps={self.eps}, clip={self.clip}, count={int(self.count)}"
