"""Timing shared by every ``focusgs bench`` subcommand (reporting: :mod:`focusgs_warp.report`).

Times are medians over ``repeats`` runs after ``warmup`` runs. On CUDA each run is bracketed by
``torch.cuda.synchronize`` so the wall clock covers the GPU work; on CPU Warp launches are
synchronous. Every result row records the device name (the GPU's product name on CUDA).
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections import defaultdict
from collections.abc import Callable

import torch


def synchronize(device: torch.device | str) -> None:
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_median_ms(fn: Callable[[], object], *, device, warmup: int = 2, repeats: int = 5) -> dict:
    """Median/min/max wall time of ``fn()`` in milliseconds (synchronised on CUDA)."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    samples = []
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        samples.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(samples), "min_ms": min(samples), "max_ms": max(samples),
            "repeats": repeats}


class StageTimer:
    """``with timer("name"): ...`` records synchronised wall times [ms] per stage name (a ``stage`` hook of
    ``FocusGS.forward`` and ``rasterize``)."""

    def __init__(self, device) -> None:
        self.device, self.times = device, defaultdict(list)

    @contextlib.contextmanager
    def __call__(self, name: str):
        synchronize(self.device)
        start = time.perf_counter()
        yield
        synchronize(self.device)
        self.times[name].append((time.perf_counter() - start) * 1e3)

    def medians(self) -> dict[str, float]:
        return {k: statistics.median(v) for k, v in self.times.items()}

    def run(self, fn: Callable[["StageTimer"], object], *, warmup: int, repeats: int):
        """``fn(self)`` ``warmup + repeats`` times, keeping only the last ``repeats`` runs' times; the last result."""
        result = None
        for i in range(warmup + repeats):
            if i == warmup:
                self.times.clear()
            result = fn(self)
        return result


__all__ = ["StageTimer", "synchronize", "time_median_ms"]
