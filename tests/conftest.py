"""Shared fixtures. Integration fixtures for services live beside the tests that use them."""

from __future__ import annotations

import os

import pytest
import torch

# Small matrices: one intra-op thread is faster and keeps timings stable on 2 shared cores.
os.environ.setdefault("CTX_TORCH_THREADS", "1")


@pytest.fixture(autouse=True)
def _torch_double() -> None:
    torch.set_default_dtype(torch.float64)
