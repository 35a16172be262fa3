"""Fixtures shared by the test modules."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture
def two_threads(monkeypatch):
    """num_threads=2, and the kernels on both threads for any batch size (not only
    B >= `PARALLEL_MIN_ENVS`)."""
    from hybridq.world import kernels

    monkeypatch.setattr(kernels, "PARALLEL_MIN_ENVS", 1)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)
