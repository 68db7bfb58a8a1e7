"""Options of :class:`focusgs_warp.train.trainer.Trainer`, apart from the trainer so that a run config
(and with it every checkpoint's config) loads without importing the training loop."""

from __future__ import annotations

import math
from dataclasses import dataclass

from focusgs_warp.config import check_fields
from focusgs_warp.precision import Precision
from focusgs_warp.train.schedule import WarmupCosine


@dataclass(frozen=True)
class TrainerConfig:
    """Options of :class:`Trainer` (validated on construction)."""

    max_steps: int = 1000
    """Number of optimiser steps of the whole run (a resumed run continues up to it)."""
    batch_size: int = 1
    """Samples per step and per rank (the global batch is batch_size * world size)."""
    lr: float = 1e-4
    """AdamW learning rate of the non-backbone parameters (paper: 1e-4)."""
    backbone_lr_mult: float = 0.1
    """Backbone lr = lr * backbone_lr_mult (paper: 0.1)."""
    backbone_prefixes: tuple[str, ...] = ("backbone.",)
    """Parameter-name prefixes that mark the backbone."""
    weight_decay: float = 0.01
    """AdamW weight decay of >= 2-D parameters (biases and norm parameters get none)."""
    warmup_steps: int = 100
    """Linear warm-up steps (<= max_steps)."""
    min_lr_ratio: float = 0.1
    """Cosine decay ends at min_lr_ratio * lr at max_steps."""
    grad_clip: float = 1.0
    """Max global L2 norm of the gradients (0 disables clipping; the norm is still logged)."""
    amp: bool = False
    """float16 autocast + GradScaler. CUDA only: asking for it on CPU is a ValueError, not a silent no-op."""
    precision: Precision = Precision.FP32
    """"fp32" or "bf16" (bfloat16 autocast of the networks, TF32 matmuls, no loss scaling; Gaussians, Warp ops
    and losses stay float32: focusgs_warp.precision). Excludes ``amp``."""
    log_every: int = 10
    """Steps between scalar logs (means over the window, averaged over ranks)."""
    preview_every: int = 500
    """Steps between preview images from preview_fn (0 disables)."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (0: only at the end / on interruption)."""
    keep_checkpoints: int | None = 3
    """Keep the newest K step checkpoints in out_dir/checkpoints (None keeps all)."""
    out_dir: str = "runs/train"
    """Run folder: checkpoints/, tensorboard/, metrics.jsonl."""
    seed: int = 0
    """Seed of python/numpy/torch RNGs (offset by rank) and of the data order."""
    num_workers: int = 0
    """DataLoader worker processes (0 loads in the training process; see the module notes on resume)."""
    device: str = "auto"
    """"auto", "cpu", "cuda" or "cuda:N" (under torchrun CUDA ranks use cuda:LOCAL_RANK)."""
    find_unused_parameters: bool = False
    """DDP option: set when some parameters get no gradient in a step (costs an extra graph traversal)."""
    progress_bar: bool = True
    """Show a tqdm bar with loss and it/s on rank 0."""
    tensorboard: bool = True
    """Write TensorBoard events (skipped with a warning when tensorboard is not installed)."""
    init_from: str | None = None
    """A checkpoint (``focusgs train``'s, or a weights-only export) whose model weights a fresh run starts from;
    ignored on resume, where the run's own checkpoint wins. Weights of equal name and shape are copied, a name
    with another shape is an error, names on one side only are logged (e.g. a depth-init run's weights into
    FocusGS: everything but the completion blocks)."""
    freeze: tuple[str, ...] = ()
    """Parameter-name prefixes not to train (``requires_grad=False``, left out of the optimiser; the modules they
    cover stay in eval mode, so BatchNorm statistics and dropout are frozen too), e.g. ``[backbone., pixel., sky.]``
    with ``init_from`` to train completion alone on a trained base. Each prefix must name a parameter."""

    def __post_init__(self) -> None:
        check_fields(self)
        ints = {"max_steps": 1, "batch_size": 1, "warmup_steps": 0, "log_every": 1, "preview_every": 0,
                "checkpoint_every": 0, "seed": 0, "num_workers": 0}
        for name, minimum in ints.items():
            if getattr(self, name) < minimum:
                raise ValueError(f"{name}: expected an int >= {minimum}, got {getattr(self, name)!r}")
        if not all(self.freeze):
            raise ValueError(f"freeze: expected non-empty parameter-name prefixes, got {list(self.freeze)!r}")
        if self.init_from == "":
            raise ValueError("init_from: expected a checkpoint path or null, got ''")
        if self.keep_checkpoints is not None and self.keep_checkpoints < 1:
            raise ValueError(f"keep_checkpoints: expected an int >= 1 or None, got {self.keep_checkpoints!r}")
        for name in ("lr", "backbone_lr_mult", "weight_decay", "min_lr_ratio", "grad_clip"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"{name}: expected a finite number >= 0, got {getattr(self, name)!r}")
        if self.lr == 0:
            raise ValueError("lr: expected a number > 0, got 0")
        WarmupCosine(self.warmup_steps, self.max_steps, self.min_lr_ratio)  # checks warmup <= max, ratio <= 1
        if self.amp and self.precision is not Precision.FP32:
            raise ValueError(f"precision: {self.precision.value!r} excludes amp=True (float16); choose one")
        if not self.out_dir:
            raise ValueError(f"out_dir: expected a non-empty path string, got {self.out_dir!r}")


__all__ = ["TrainerConfig"]
