"""A tensor storage that keeps each transition's entries next to each other in memory."""

from __future__ import annotations

from collections import defaultdict

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage

__all__ = ["PackedTensorStorage"]


class PackedTensorStorage(LazyTensorStorage):
    """A :class:`~torchrl.data.LazyTensorStorage` whose entries of one dtype share one buffer.

    ``LazyTensorStorage`` allocates one tensor per entry, so sampling ``B`` random rows of a
    large buffer misses the caches ``B`` times per entry (11 entries for a Fetch transition).
    Here every entry is a column slice of one ``[max_size, D]`` buffer per dtype: a sampled row's
    entries sit in a few adjacent cache lines, read once for all of them. Same API, same
    contents (the entries are strided views); measured in ``bench/her_sampling.py``.

    Only for TensorDict data and 1-dimensional storages (``ndim=1``).
    """

    def _init_standard(self, data) -> None:
        if not isinstance(data, TensorDictBase) or self.ndim != 1:
            raise TypeError(
                "PackedTensorStorage stores TensorDicts in a 1-dimensional storage; use LazyTensorStorage otherwise."
            )
        if self.device == "auto":
            self.device = data.device
        n = self.max_size
        leaves = list(data.items(include_nested=True, leaves_only=True))
        widths: dict[torch.dtype, int] = defaultdict(int)
        for _, value in leaves:
            widths[value.dtype] += value.numel()
        buffers = {dtype: torch.empty(n, width, dtype=dtype, device=self.device) for dtype, width in widths.items()}
        offsets: dict[torch.dtype, int] = defaultdict(int)
        out = TensorDict({}, batch_size=[n], device=self.device)
        for key, value in leaves:
            start, width = offsets[value.dtype], value.numel()
            column = buffers[value.dtype][:, start : start + width]
            out.set(key, column.unflatten(1, value.shape) if value.ndim else column.squeeze(1))
            offsets[value.dtype] += width
        self._storage = out
        self.initialized = True
