"""Optimiser parameter groups and the learning-rate schedule of FocusGS training.

AdamW with lr 1e-4 and the image backbone at 0.1x (paper "Implementation Details"), linear warm-up, then
cosine decay to ``min_lr_ratio * lr``.

Weight decay: parameters with at most one dimension (biases, the scales and shifts of BatchNorm /
LayerNorm / GroupNorm, per-channel scalars such as learned temperatures) get no weight decay, as in
BERT / ViT / DETR practice: decaying them pulls normalisation gains towards 0 rather than regularising.
Every parameter with two or more dimensions (linear and conv weights, embeddings) is decayed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn as nn


def _check_rate(name: str, value, *, allow_zero: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite number {bound}, got {value!r}")
    return float(value)


def param_groups(
    model: nn.Module,
    *,
    lr: float,
    weight_decay: float,
    backbone_prefixes: Sequence[str] = ("backbone.",),
    backbone_lr_mult: float = 0.1,
) -> list[dict]:
    """AdamW parameter groups: (backbone | rest) x (decay | no decay), empty groups dropped.

    A parameter belongs to the backbone when its name (as in ``model.named_parameters()``, with a DDP
    ``module.`` prefix removed) starts with one of ``backbone_prefixes``; its lr is
    ``lr * backbone_lr_mult``. Frozen parameters (``requires_grad=False``) are left out. Each group has
    the keys ``params``, ``lr``, ``weight_decay`` and ``name`` ("backbone", "backbone_no_decay", "rest",
    "rest_no_decay"), in that order.

    Raises:
        TypeError / ValueError: bad ``model``, rates or prefixes; no trainable parameter at all.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model: expected a torch.nn.Module, got {type(model).__name__}")
    lr = _check_rate("lr", lr, allow_zero=False)
    weight_decay = _check_rate("weight_decay", weight_decay, allow_zero=True)
    backbone_lr_mult = _check_rate("backbone_lr_mult", backbone_lr_mult, allow_zero=True)
    if isinstance(backbone_prefixes, str) or not all(isinstance(p, str) and p for p in backbone_prefixes):
        raise TypeError(f"backbone_prefixes: expected a sequence of non-empty strings, got {backbone_prefixes!r}")
    module = getattr(model, "module", model) if isinstance(model, nn.parallel.DistributedDataParallel) else model
    buckets: dict[str, list[torch.nn.Parameter]] = {k: [] for k in
                                                     ("backbone", "backbone_no_decay", "rest", "rest_no_decay")}
    for name, param in module.named_parameters():
        if not param.requires_grad:
            continue
        part = "backbone" if any(name.startswith(p) for p in backbone_prefixes) else "rest"
        buckets[part if param.ndim >= 2 else part + "_no_decay"].append(param)
    groups = []
    for key, params in buckets.items():
        if params:
            group_lr = lr * backbone_lr_mult if key.startswith("backbone") else lr
            decay = weight_decay if not key.endswith("no_decay") else 0.0
            groups.append({"params": params, "lr": group_lr, "weight_decay": decay, "name": key})
    if not groups:
        raise ValueError("model: has no trainable parameters")
    return groups


@dataclass(frozen=True)
class WarmupCosine:
    """Learning-rate factor of optimizer step ``s`` (0-based count of steps already taken).

    ``s < warmup_steps``: linear warm-up ``(s + 1) / warmup_steps`` (the first step is not wasted at lr 0;
    full lr is reached at step ``warmup_steps - 1``). Then cosine decay from 1 at ``s = warmup_steps``
    to ``min_lr_ratio`` at ``s = total_steps``; steps past ``total_steps`` stay at ``min_lr_ratio``
    (that is the schedule's definition, not a clamp of an input).
    """

    warmup_steps: int
    """Number of warm-up steps (0: start at full lr)."""
    total_steps: int
    """Step at which the cosine reaches ``min_lr_ratio`` (normally the run's max_steps)."""
    min_lr_ratio: float = 0.1
    """Final lr as a fraction of the base lr, in [0, 1]."""
    anchor: tuple[int, float] | None = None
    """``(step, factor)``: from ``step`` on, a cosine from ``factor`` down to ``min_lr_ratio`` at
    ``total_steps`` replaces the original one (a resumed run whose ``total_steps`` changed keeps its lr
    continuous this way: :meth:`replanned`). None: the plain warm-up + cosine."""

    def __post_init__(self) -> None:
        for name, minimum in (("warmup_steps", 0), ("total_steps", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
        if self.warmup_steps > self.total_steps:
            raise ValueError(f"warmup_steps: expected <= total_steps ({self.total_steps}), got {self.warmup_steps}")
        ratio = self.min_lr_ratio
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 <= ratio <= 1.0:
            raise ValueError(f"min_lr_ratio: expected a number in [0, 1], got {ratio!r}")
        if self.anchor is not None:
            a_step, a_factor = self.anchor
            if not (isinstance(a_step, int) and self.warmup_steps <= a_step and 0 <= a_factor <= 1):
                raise ValueError(f"anchor: expected (step >= warmup_steps, factor in [0, 1]), got {self.anchor!r}")

    def replanned(self, step: int, total_steps: int) -> "WarmupCosine":
        """This schedule up to ``step``, then a cosine from its factor at ``step`` to ``min_lr_ratio`` at
        the new ``total_steps``: the lr stays continuous at ``step`` and ends where a plain schedule ends.

        During warm-up the plain schedule with the new total is already continuous (the cosine starts
        at ``warmup_steps`` whatever the total), so no anchor is set there.
        """
        if step <= self.warmup_steps or total_steps <= step:
            return WarmupCosine(self.warmup_steps, total_steps, self.min_lr_ratio)
        return WarmupCosine(self.warmup_steps, total_steps, self.min_lr_ratio, (step, self(step)))

    def __call__(self, step: int) -> float:
        if step < 0:
            raise ValueError(f"step: expected an int >= 0, got {step}")
        if self.anchor is not None and step >= self.anchor[0]:
            a_step, a_factor = self.anchor
            span = self.total_steps - a_step
            progress = min(1.0, (step - a_step) / span) if span > 0 else 1.0
            cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
            return self.min_lr_ratio + (a_factor - self.min_lr_ratio) * cosine
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        span = self.total_steps - self.warmup_steps
        progress = min(1.0, (step - self.warmup_steps) / span) if span > 0 else 1.0
        cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.min_lr_ratio + (1.0 - self.min_lr_ratio) * cosine

    def build(self, optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LambdaLR:
        """A LambdaLR applying this factor to every group's initial lr.

        The factor is wrapped in a plain function so the scheduler's state_dict holds only the step
        count and base lrs: a resumed run uses the schedule of its current config (e.g. a longer
        ``total_steps``) instead of resurrecting the old one.
        """
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: self(step))


__all__ = ["WarmupCosine", "param_groups"]
