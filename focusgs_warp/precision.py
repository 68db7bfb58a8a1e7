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
from enum import Enum

import torch


class Precision(str, Enum):
    """Numeric precision of the network parts (module docstring)."""

    FP32 = "fp32"  # strict float32, TF32 off: the reference
    BF16 = "bf16"  # bfloat16 autocast of the networks, TF32 matmuls, no loss scaling


def check_precision(precision: Precision | str, *, name: str = "precision", expected: str = "") -> Precision:
    """``precision`` as a :class:`Precision` (a command-line string is accepted); other values are a ValueError.
    ``expected`` prefixes the accepted names in the message (``resolve_precision`` adds "auto")."""
    try:
        return Precision(precision)
    except ValueError:
        names = [p.value for p in Precision]
        raise ValueError(f"{name}: expected {expected}one of {names}, got {precision!r}") from None


AUTO = "auto"
"""Command-line precision that resolves per device (:func:`resolve_precision`): bf16 on CUDA, fp32 elsewhere."""


def resolve_precision(precision: Precision | str, device: torch.device | str, *, name: str = "precision") -> Precision:
    """``precision``, with ``"auto"`` resolved for ``device``: bf16 on CUDA (the default of eval and demo there: a
    trained gpu-scale FocusGS renders 43.9 to 47.9 dB from fp32 on an H200, the demo checkpoint 53.8 dB or more on
    CPU), fp32 on CPU, where bf16 autocast is slower than float32."""
    if precision == AUTO:
        return Precision.BF16 if torch.device(device).type == "cuda" else Precision.FP32
    return check_precision(precision, name=name, expected=f"{AUTO!r} or ")


def add_precision_argument(parser) -> None:
    """The ``--precision`` option of the commands that run a trained model (eval, demo), default ``"auto"``."""
    parser.add_argument("--precision", default=AUTO, help="fp32, bf16 (bfloat16 autocast of the networks) or auto "
                        "(default: bf16 on CUDA, fp32 on CPU)")


def configure(precision: Precision | str) -> None:
    """Process-wide matmul settings for ``precision``: TF32 on with bf16, off with fp32."""
    tf32 = check_precision(precision) is Precision.BF16
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32


def autocast(device: torch.device | str, precision: Precision | str):
    """The autocast context of ``precision`` on ``device`` (a no-op context for fp32)."""
    if check_precision(precision) is Precision.FP32:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)


__all__ = ["AUTO", "Precision", "add_precision_argument", "autocast", "check_precision", "configure",
           "resolve_precision"]
