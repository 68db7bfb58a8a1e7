"""Training logs of rank 0: a tqdm progress bar, TensorBoard scalars/images and a JSON-lines scalar log.

TensorBoard is optional: when ``torch.utils.tensorboard`` cannot be imported (package ``tensorboard``
missing) one warning is logged and only the progress bar and ``metrics.jsonl`` are written.
``metrics.jsonl`` gets one line ``{"step": s, "time": unix_s, "<tag>": value, ...}`` per logging step
(appended and flushed). On start the file is trimmed to the lines of steps <= the run's first step
(:func:`trim_metrics`): a resumed run continues the log of its checkpoint's step without repeating the
steps logged after that checkpoint, and a half-written last line of a killed run is dropped.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Mapping

import torch

from focusgs_warp.atomic import write_bytes_atomic

log = logging.getLogger("focusgs_warp.train")


def normalize_image(image: torch.Tensor, *, low: float | None = None, high: float | None = None) -> torch.Tensor:
    """Affine map of ``image`` ([H, W] or [3, H, W]) to [0, 1] for previews (e.g. depth [m] or a loss map).

    ``low`` / ``high`` default to the finite min / max; values outside [low, high] end outside [0, 1]
    (TensorBoard then saturates them); non-finite values become 0.
    """
    x = image.detach().float()
    finite = torch.isfinite(x)
    if low is None or high is None:
        vals = x[finite]
        lo = float(vals.min()) if vals.numel() else 0.0
        hi = float(vals.max()) if vals.numel() else 1.0
        low = lo if low is None else low
        high = hi if high is None else high
    scale = 1.0 / (high - low) if high > low else 1.0
    return torch.where(finite, (x - low) * scale, torch.zeros_like(x))


def check_preview_image(name: str, image) -> tuple[torch.Tensor, str]:
    """Validate one preview image; returns (CPU tensor, TensorBoard dataformats "CHW" or "HW").

    Expected: a float tensor in [0, 1] or uint8, shaped [3, H, W] or [H, W]. Raises TypeError/ValueError
    naming the image.
    """
    if not isinstance(image, torch.Tensor):
        raise TypeError(f"preview_fn()[{name!r}]: expected a torch.Tensor, got {type(image).__name__}")
    if not (image.dtype.is_floating_point or image.dtype == torch.uint8):
        raise TypeError(f"preview_fn()[{name!r}]: expected a float or uint8 tensor, got {image.dtype}")
    if image.dim() == 2:
        fmt = "HW"
    elif image.dim() == 3 and image.shape[0] == 3:
        fmt = "CHW"
    else:
        raise ValueError(f"preview_fn()[{name!r}]: expected shape [3, H, W] or [H, W], got {list(image.shape)}")
    if image.numel() == 0:
        raise ValueError(f"preview_fn()[{name!r}]: empty image of shape {list(image.shape)}")
    image = image.detach().cpu()
    return (image.float() if image.dtype.is_floating_point else image), fmt


def trim_metrics(path: str, step: int) -> int:
    """Keep only the lines of ``path`` (JSON lines) with ``"step" <= step``; returns how many were dropped.

    Unparseable lines (a write cut by a kill) are dropped too. The file is rewritten atomically; a
    missing file is left missing.
    """
    if not os.path.isfile(path):
        return 0
    with open(path, encoding="utf-8") as f:
        lines = f.readlines()
    keep = []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= step and line.endswith("\n"):
            keep.append(line)
    if len(keep) == len(lines):
        return 0
    write_bytes_atomic(path, "".join(keep).encode("utf-8"))
    return len(lines) - len(keep)


class TrainLogger:
    """Progress bar + TensorBoard + ``metrics.jsonl`` for rank 0; every method is a no-op when disabled.

    Args:
        out_dir: folder of the run; TensorBoard events go to ``out_dir/tensorboard``.
        enabled: False on ranks other than 0.
        total / initial: progress-bar length and start (the resumed step).
        progress: show the tqdm bar.
        tensorboard: write TensorBoard events (when the package is importable).
    """

    def __init__(self, out_dir: str, *, enabled: bool, total: int, initial: int = 0, progress: bool = True,
                 tensorboard: bool = True) -> None:
        self.enabled = enabled
        self.writer = None
        self.bar = None
        self._jsonl = None
        if not enabled:
            return
        os.makedirs(out_dir, exist_ok=True)
        metrics = os.path.join(out_dir, "metrics.jsonl")
        dropped = trim_metrics(metrics, initial)
        if dropped:
            log.info("%s: dropped %d line(s) logged after step %d (the run resumes there)", metrics, dropped, initial)
        self._jsonl = open(metrics, "a", encoding="utf-8")
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:
                log.warning("TensorBoard logging disabled: torch.utils.tensorboard unavailable (%s)", exc)
            else:
                self.writer = SummaryWriter(log_dir=os.path.join(out_dir, "tensorboard"), purge_step=initial or None)
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="it", dynamic_ncols=True, desc="train")

    def log_scalars(self, step: int, scalars: Mapping[str, float], *, prefix: str = "train/") -> None:
        """One scalar per tag ``prefix + key`` at ``step`` (non-finite values are written as null in JSON)."""
        if not self.enabled:
            return
        row = {"step": int(step), "time": round(time.time(), 3)}
        for key, value in scalars.items():
            value = float(value)
            if self.writer is not None:
                self.writer.add_scalar(prefix + key, value, step)
            row[prefix + key] = value if math.isfinite(value) else None
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()

    def log_images(self, step: int, images: Mapping[str, torch.Tensor], *, prefix: str = "preview/") -> None:
        """Images from ``preview_fn`` (validated by :func:`check_preview_image`) at ``step``."""
        if not self.enabled:
            return
        for name, image in images.items():
            tensor, fmt = check_preview_image(name, image)
            if self.writer is not None:
                self.writer.add_image(prefix + name, tensor, step, dataformats=fmt)

    def progress(self, n: int = 1, **postfix: float) -> None:
        """Advance the bar by ``n`` steps and show ``postfix`` (e.g. loss=...)."""
        if self.bar is None:
            return
        self.bar.update(n)
        if postfix:
            self.bar.set_postfix({k: f"{v:.4g}" for k, v in postfix.items()}, refresh=False)

    def flush(self) -> None:
        """Push pending TensorBoard events to disk."""
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        """Close the bar, the writer and the JSON-lines file."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self._jsonl is not None:
            self._jsonl.close()
            self._jsonl = None


__all__ = ["TrainLogger", "check_preview_image", "normalize_image", "trim_metrics"]
