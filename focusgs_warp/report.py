"""Reporting shared by eval, the benchmarks, scripts and notebooks: device names, markdown tables,
atomic JSON / text files and the versions a result depends on."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Sequence

import numpy
import torch

from focusgs_warp.atomic import write_bytes_atomic


def device_name(device: torch.device | str) -> str:
    """Human-readable name of the device: the GPU's product name, or the CPU's and its core count."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def print_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """Print rows as a markdown table (only ``columns``, in that order) and return the text."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1e4 else f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(fmt(row.get(c)) for c in columns) + " |")
    text = "\n".join(lines)
    print(text)
    return text


def write_json(path: str, payload: dict | list, *, indent: int = 2) -> None:
    """Write ``payload`` as JSON atomically (``atomic.write_bytes_atomic``: temp file in the same folder, then
    rename; a payload that cannot be serialised raises before anything is written)."""
    write_bytes_atomic(path, json.dumps(payload, indent=indent).encode("utf-8"))


def write_text(path: str, text: str) -> None:
    """Write ``text`` (UTF-8) atomically with the user's umask (``atomic.write_bytes_atomic``)."""
    write_bytes_atomic(path, text.encode("utf-8"))


def environment() -> dict:
    """Versions that a benchmark result depends on."""
    import warp  # optional here: the version only (importing Warp costs a second)

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "warp": warp.__version__,
        "numpy": numpy.__version__,
        "cuda_available": torch.cuda.is_available(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "cpu_threads": torch.get_num_threads(),
    }


__all__ = ["device_name", "environment", "print_table", "write_json", "write_text"]
