"""A tensor storage that keeps each transition's entries next to each other in memory."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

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
    contents (the entries are strided views); sampling speed: docs/benchmarks.md, "HER sampling".

    Only for TensorDict data and 1-dimensional storages (``ndim=1``).

    Args:
        max_size: capacity in rows (transitions).

    Keyword Args:
        device: device of the buffers (``"auto"``: the first write's).
        ndim: must be 1.
        compilable, consolidated, shared_init, cleanup_memmap: as :class:`~torchrl.data.LazyTensorStorage`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_demo.data import PackedTensorStorage
        >>> storage = PackedTensorStorage(100)
        >>> storage.set(range(4), TensorDict({"a": torch.zeros(4, 3), "b": torch.ones(4, 2)}, batch_size=[4]))
        >>> storage.get([0, 1])["b"].shape
        torch.Size([2, 2])
    """

    def _init_standard(self, data) -> None:
        if not isinstance(data, TensorDictBase) or self.ndim != 1:
            raise TypeError("PackedTensorStorage stores TensorDicts in a 1-dimensional storage; use LazyTensorStorage otherwise.")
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

    def dumps(self, path) -> None:
        """Writes the filled rows only (``len(self)`` of them, not the capacity: a run's resumable state
        grows with its data, not with ``buffer_size``), each entry a memory-mapped file, and the length
        and capacity in ``storage_metadata.json``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        n = len(self)
        if n:
            self._storage[:n].memmap(path / "rows", num_threads=0)
        (path / "storage_metadata.json").write_text(json.dumps({"len": n, "max_size": self.max_size, "format": "packed-rows-v1"}))

    def loads(self, path) -> None:
        """Restores what :meth:`dumps` wrote (into this storage's capacity, which must hold it)."""
        path = Path(path)
        meta = json.loads((path / "storage_metadata.json").read_text())
        if meta.get("format") != "packed-rows-v1":
            return super().loads(path)  # a state written by LazyTensorStorage (the whole capacity)
        n = int(meta["len"])
        if n > self.max_size:
            raise ValueError(f"PackedTensorStorage.loads: {path} holds {n} rows, this storage only {self.max_size}.")
        if n:
            rows = TensorDict.load_memmap(path / "rows")
            if not self.initialized:
                self._init_standard(rows[0])
            self._storage[:n] = rows
        self._len = n
