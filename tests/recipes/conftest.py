import pytest
import torch


@pytest.fixture(autouse=True)
def restore_torch_threads():
    """`build` sets torch's thread count from the config; give every test the count it found."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
