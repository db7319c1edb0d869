"""HERSampler keeps its bookkeeping on the storage's device.

No GPU is needed for the first tests: they check that every tensor the sampler itself creates
(layout, indices, random draws) is created on the storage's device, read from the calls made
in ``torchrl_demo/data/her.py``. The ``gpu`` test runs the whole path on a CUDA storage.
"""

import sys

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_demo.data.her as her_module
from tests.data.test_her import check_future, episodes
from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.envs import SparseGoalReward

FACTORIES = {
    torch.zeros,
    torch.ones,
    torch.full,
    torch.empty,
    torch.arange,
    torch.rand,
    torch.randint,
    torch.randn,
    torch.tensor,
    torch.as_tensor,
    torch.linspace,
}


class RecordFactories(TorchFunctionMode):
    """Records each tensor factory called from her.py with the device and generator it got."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and sys._getframe(1).f_code.co_filename == her_module.__file__:
            caller = sys._getframe(1)
            self.calls.append((func.__name__, caller.f_lineno, kwargs.get("device"), kwargs.get("generator")))
        return func(*args, **kwargs)


def created_off_device(calls, device):
    """Factory calls that do not create on ``device`` (a draw from a generator may use the
    generator's own device; the sampler moves it)."""
    bad = []
    for name, line, dev, gen in calls:
        if dev is not None and torch.device(dev) == device:
            continue
        if gen is not None and dev is not None and torch.device(dev) == gen.device:
            continue
        bad.append(f"torch.{name} at her.py:{line} (device={dev})")
    return bad


@pytest.mark.parametrize("storage_cls", [LazyTensorStorage, PackedTensorStorage])
@pytest.mark.parametrize("strategy", ["future", "episode"])
def test_every_tensor_the_sampler_creates_follows_the_storage_device(storage_cls, strategy):
    rb = TensorDictReplayBuffer(
        storage=storage_cls(64), sampler=HERSampler(SparseGoalReward(0.05), strategy=strategy), batch_size=256
    )
    with RecordFactories() as rec:
        for i in range(8):  # fills, wraps, overwrites episode heads
            rb.extend(episodes([10], first_id=i))
            rb.sample()
        row = torch.arange(3)
        rb.storage.set(row, rb.storage.get(row), set_cursor=False)  # an unseen write: a rebuild
        batch = rb.sample()
        rb.add(episodes([1], first_id=9)[0])  # a one-step episode
        rb.sample()
        rb._sampler.sample_episodes(episodes([5, 5]), 32)
    assert rec.calls, "the recorder saw no factory call from her.py"
    device = rb.storage._storage.device
    assert created_off_device(rec.calls, device) == []
    sampler = rb._sampler
    assert sampler._index.to_end.device == device and sampler._index.from_start.device == device
    assert batch["her_relabelled"].device == device


def test_a_generator_on_another_device_is_used_and_its_draws_moved():
    gen = torch.Generator().manual_seed(0)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(64), sampler=HERSampler(SparseGoalReward(0.05)), batch_size=256, generator=gen
    )
    with RecordFactories() as rec:
        rb.extend(episodes([10] * 3))
        rb.sample()
    assert any(g is gen for *_, g in rec.calls), "the buffer's generator was not used"
    assert created_off_device(rec.calls, torch.device("cpu")) == []


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("storage_cls", [LazyTensorStorage, PackedTensorStorage])
def test_cuda_storage(storage_cls):
    for generator in (None, torch.Generator().manual_seed(0)):
        rb = TensorDictReplayBuffer(
            storage=storage_cls(125, device="cuda"),
            sampler=HERSampler(SparseGoalReward(0.05)),
            batch_size=2048,
            generator=generator,
        )
        lengths = {}
        for i in range(20):  # full and wrapping
            rb.extend(episodes([5 + i % 7], first_id=i))
            lengths[i] = 5 + i % 7
            batch = rb.sample()
            assert batch.device.type == "cuda" and batch["her_relabelled"].device.type == "cuda"
            check_future(batch.cpu(), lengths)
        assert rb._sampler._index.to_end.device.type == "cuda"
        row = torch.arange(3, device="cuda")
        rb.storage.set(row, rb.storage.get(row), set_cursor=False)  # unseen write: rebuilt on the GPU
        check_future(rb.sample().cpu(), lengths)
        sample = rb._sampler.sample_episodes(episodes([4, 6]).to("cuda"), 64)
        assert sample.device.type == "cuda"
