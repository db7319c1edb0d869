"""The multilayer perceptron every network of the project is built from."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

__all__ = ["mlp"]


def mlp(in_dim: int, out_dim: int, hidden: Sequence[int], *, layer_norm: bool = False) -> nn.Sequential:
    """``Linear-ReLU`` blocks of widths ``hidden`` followed by a linear output layer.

    Args:
        in_dim: input size.
        out_dim: output size.
        hidden: widths of the hidden layers.

    Keyword Args:
        layer_norm: ``Linear-LayerNorm-ReLU`` blocks (RLPD's and RFCL's critics, against value
            over-estimation on actions away from the data).

    Returns:
        An ``nn.Sequential``.
    """
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), *([nn.LayerNorm(width)] if layer_norm else []), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)
