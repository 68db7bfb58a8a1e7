"""Warp runtime glue: one-time initialisation and torch-device -> Warp-device mapping.

Every op calls :func:`init` before its first ``wp.from_torch`` and launches on :func:`warp_device`
of its input tensors inside :func:`stream_scope`, so CUDA work runs on torch's current stream.
"""

from __future__ import annotations

import contextlib
import os

import torch

_initialised = False


def init() -> None:
    """Initialise Warp once per process (warnings only; kernel cache from ``WARP_CACHE_PATH`` if set)."""
    global _initialised
    if _initialised:
        return
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no banner or per-module load lines
    cache = os.environ.get("WARP_CACHE_PATH")
    if cache:
        wp.config.kernel_cache_dir = cache
    wp.init()
    _initialised = True


def warp_device(device: torch.device | str) -> str:
    """Warp device string for a torch device ("cpu" or "cuda:N")."""
    device = torch.device(device)
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index}"
    raise ValueError(f"device: expected a CPU or CUDA tensor, got device {device}")


@contextlib.contextmanager
def stream_scope(device: torch.device | str):
    """Run Warp launches on torch's current stream of ``device`` (no-op on CPU)."""
    import warp as wp

    device = torch.device(device)
    if device.type != "cuda":
        yield
        return
    with wp.ScopedStream(wp.stream_from_torch(device)):
        yield
