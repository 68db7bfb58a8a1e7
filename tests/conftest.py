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


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> str:
    """A synthetic dataset root with one 24x40 sample in ``train`` and in ``test`` (built once per session)."""
    from focusgs_warp.data.build import build_dataset

    root = str(tmp_path_factory.mktemp("tiny_dataset"))
    scene = os.path.join(os.path.dirname(__file__), "..", "scenes", "street_0001.usda")
    for split in ("train", "test"):
        build_dataset([scene], root, split=split, resolution=(24, 40), samples_per_scene=1, spp=1, progress=False)
    return root

