"""Ambiguity-mask diagnostics (paper Table "ambiguity masks"): recall / precision / IoU of a query mask
against a high-error mask. The masks themselves (manifold, random, RGB edges, oracle error) are made by
:mod:`focusgs_warp.model.query_sources`.

All masks are ``[V, H, W]`` bool. Scores count pixels: ``TP = |pred & target|``, recall ``TP / |target|``,
precision ``TP / |pred|``, IoU ``TP / |pred | target|``; a ratio whose denominator is 0 is NaN (undefined,
e.g. the recall of an empty target), never a made-up 0 or 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from focusgs_warp.checks import check_tensor


@dataclass(frozen=True)
class MaskScores:
    """Recall / precision / IoU of a predicted mask against a target mask.

    Attributes:
        recall, precision, iou: ``[V]`` float64 per view (NaN where undefined).
        overall_recall, overall_precision, overall_iou: pooled over every pixel of every view.
    """

    recall: torch.Tensor
    precision: torch.Tensor
    iou: torch.Tensor
    overall_recall: float
    overall_precision: float
    overall_iou: float


def _ratio(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    num, den = num.double(), den.double()
    return torch.where(den > 0, num / den.clamp_min(1), torch.full_like(num, math.nan))


def mask_scores(pred: torch.Tensor, target: torch.Tensor) -> MaskScores:
    """Score ``pred`` against ``target`` (both ``[V, H, W]`` bool, same device)."""
    dims: dict[str, int] = {}
    check_tensor("pred", pred, ("V", "H", "W"), dims=dims, dtype=torch.bool)
    check_tensor("target", target, ("V", "H", "W"), dims=dims, dtype=torch.bool, device=pred.device)
    tp = (pred & target).flatten(1).sum(1)
    n_pred, n_target = pred.flatten(1).sum(1), target.flatten(1).sum(1)
    union = (pred | target).flatten(1).sum(1)
    recall, precision, iou = _ratio(tp, n_target), _ratio(tp, n_pred), _ratio(tp, union)
    tot = [x.sum().reshape(1) for x in (tp, n_target, n_pred, union)]
    return MaskScores(
        recall=recall.cpu(), precision=precision.cpu(), iou=iou.cpu(),
        overall_recall=float(_ratio(tot[0], tot[1])), overall_precision=float(_ratio(tot[0], tot[2])),
        overall_iou=float(_ratio(tot[0], tot[3])))


__all__ = ["MaskScores", "mask_scores"]
