"""Numeric precision of the network parts: ``"fp32"`` (strict float32) or ``"bf16"`` (mixed).

``bf16``: bfloat16 autocast around the networks (backbone, U-Net and its attention, completion MLPs and
deformable attention), TF32 for the float32 matmuls and convolutions that remain. What must stay exact
stays float32 with autocast off inside the modules: rays and camera geometry, the decoded Gaussians, the
Warp ops (ambiguity mask, lifting, sampling, sparse conv, rasterizer) and the losses on the renders.
bf16 needs no loss scaling (its exponent range is float32's); it runs on CPU too (slowly, for tests).
``fp32`` sets TF32 off, so float32 results are the reference.
"""

from __future__ import annotations

import contextlib

import torch

PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str, *, name: str = "precision") -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"{name}: expected one of {PRECISIONS}, got {precision!r}")
    return precision


def configure(precision: str) -> None:
    """Process-wide matmul settings for ``precision``: TF32 on with bf16, off with fp32."""
    check_precision(precision)
    tf32 = precision == "bf16"
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32


def autocast(device: torch.device | str, precision: str):
    """The autocast context of ``precision`` on ``device`` (a no-op context for fp32)."""
    check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)


__all__ = ["PRECISIONS", "autocast", "check_precision", "configure"]
