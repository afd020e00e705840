"""Benchmarks pin torch's thread count for their timings: every test here gets it back afterwards."""
import pytest
import torch


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
