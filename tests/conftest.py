"""Shared fixtures: every device test runs on CPU always and on each CUDA device when present."""

from __future__ import annotations

import os

import pytest
import torch

# One kernel cache per test run keeps parallel CI jobs from filling the same cache directory.
os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.expanduser("~"), ".cache", "focusgs-warp-tests"))


def _devices() -> list[str]:
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    return devices


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    """A torch device: "cpu", then every CUDA device."""
    return torch.device(request.param)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
