"""The resumable state of PackedTensorStorage holds the filled rows, not the capacity."""

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from torchrl_demo.data import PackedTensorStorage


def _size(path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def rows(n, start=0):
    return TensorDict({"a": torch.randn(n, 3), "b": torch.arange(start, start + n), "next": {"c": torch.rand(n, 2) > 0.5}}, [n])


def test_dumps_writes_the_filled_rows_and_loads_them_back(tmp_path):
    rb = TensorDictReplayBuffer(storage=PackedTensorStorage(100_000), batch_size=4)
    data = rows(500)
    rb.extend(data)
    rb.dumps(tmp_path / "small")
    assert _size(tmp_path / "small") < 100 * 500 * 40  # a few kB per row group, nowhere near 100,000 rows
    back = TensorDictReplayBuffer(storage=PackedTensorStorage(100_000), batch_size=4)
    back.loads(tmp_path / "small")
    assert len(back) == 500
    assert (back.storage._storage[:500].select(*data.keys(True, True)) == data).all()
    more = rows(10, start=500)
    rb.extend(more)
    back.extend(more)  # the writer continues where it was
    keys = list(data.keys(True, True))
    assert (back.storage._storage[:510].select(*keys) == rb.storage._storage[:510].select(*keys)).all()


def test_a_full_wrapped_storage_round_trips(tmp_path):
    rb = TensorDictReplayBuffer(storage=PackedTensorStorage(300), batch_size=4)
    for i in range(4):
        rb.extend(rows(100, start=100 * i))  # wraps: rows 0..99 hold 300..399
    rb.dumps(tmp_path / "s")
    back = TensorDictReplayBuffer(storage=PackedTensorStorage(300), batch_size=4)
    back.loads(tmp_path / "s")
    assert len(back) == 300 and back.storage._storage["b"][:100].tolist() == list(range(300, 400))
    rb.extend(rows(50, start=400))
    back.extend(rows(50, start=400))
    assert torch.equal(back.storage._storage["b"], rb.storage._storage["b"])
