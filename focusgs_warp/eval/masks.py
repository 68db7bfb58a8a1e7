"""Ambiguity-mask diagnostics (paper Table "ambiguity masks"): scores against a high-error mask and the
comparison masks (random with matched density, RGB edges, oracle error).

All masks are ``[V, H, W]`` bool. Scores count pixels: ``TP = |pred & target|``, recall ``TP / |target|``,
precision ``TP / |pred|``, IoU ``TP / |pred | target|``; a ratio whose denominator is 0 is NaN (undefined,
e.g. the recall of an empty target), never a made-up 0 or 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from focusgs_warp.checks import check_finite_float, check_tensor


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


def random_mask(like: torch.Tensor, *, density: float | None = None,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniformly random mask with a fixed number of pixels per view.

    Args:
        like: ``[V, H, W]`` bool; with ``density=None`` view v gets exactly ``like[v].sum()`` pixels (matched
            density), otherwise ``round(density * H * W)`` pixels per view.
        density: fraction in [0, 1] or None.
        generator: CPU ``torch.Generator`` (draws are made on the CPU, then moved to ``like``'s device).

    Returns:
        ``[V, H, W]`` bool on ``like``'s device.
    """
    check_tensor("like", like, ("V", "H", "W"), dtype=torch.bool)
    v, h, w = like.shape
    if density is None:
        counts = like.flatten(1).sum(1).cpu()
    else:
        density = check_finite_float("density", density, minimum=0.0)
        if density > 1.0:
            raise ValueError(f"density: expected a fraction in [0, 1], got {density}")
        counts = torch.full((v,), round(density * h * w), dtype=torch.int64)
    scores = torch.rand(v, h * w, generator=generator, dtype=torch.float64)
    ranks = torch.argsort(torch.argsort(scores, dim=1), dim=1)
    return (ranks < counts[:, None]).reshape(v, h, w).to(like.device)


def _to_uint8_grey(images: torch.Tensor) -> np.ndarray:
    import cv2

    arr = images.detach().cpu()
    if arr.dtype != torch.uint8:
        arr = (arr.float().clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    arr = arr.numpy()
    return np.stack([cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY) for img in arr])


def rgb_edge_mask(images: torch.Tensor, *, low_threshold: float = 100.0, high_threshold: float = 200.0,
                  kernel_size: int = 3) -> torch.Tensor:
    """OpenCV Canny edges of each view's grey image, dilated like the ambiguity mask.

    Args:
        images: ``[V, H, W, 3]`` RGB, uint8 or float in [0, 1] (floats are clamped, scaled by 255 and rounded).
        low_threshold, high_threshold: Canny hysteresis thresholds on the 0-255 grey scale.
        kernel_size: odd side of the square dilation (same rule as ``ambiguity_mask``; 1 = raw edges).

    Returns:
        ``[V, H, W]`` bool on ``images``' device.
    """
    import cv2

    from focusgs_warp.ops.ambiguity import check_kernel_size, dilate_mask

    check_tensor("images", images, ("V", "H", "W", 3))
    if images.dtype != torch.uint8 and not images.dtype.is_floating_point:
        raise TypeError(f"images: expected uint8 or a float dtype, got {images.dtype}")
    low = check_finite_float("low_threshold", low_threshold, minimum=0.0)
    high = check_finite_float("high_threshold", high_threshold, minimum=low)
    check_kernel_size(kernel_size)
    grey = _to_uint8_grey(images)
    edges = np.stack([cv2.Canny(g, low, high) > 0 for g in grey]) if len(grey) else np.zeros(
        images.shape[:3], dtype=bool)
    return dilate_mask(torch.from_numpy(edges).to(images.device), kernel_size=kernel_size)


def oracle_error_mask(render: torch.Tensor, gt: torch.Tensor, *, top_fraction: float = 0.1) -> torch.Tensor:
    """The highest-error pixels of each view: exactly ``ceil(top_fraction * H * W)`` per view.

    The per-pixel error is the mean absolute difference over the channels. Threshold rule: pixels are ranked
    by error (ties broken by the lower flat index ``y * W + x``) and the top fraction is kept, so the mask
    has the same density in every view whatever the error scale.

    Args:
        render, gt: ``[V, H, W, C]`` float images (same range, e.g. RGB in [0, 1]).
        top_fraction: kept fraction in (0, 1].

    Returns:
        ``[V, H, W]`` bool on ``render``'s device.
    """
    dims: dict[str, int] = {}
    check_tensor("render", render, ("V", "H", "W", "C"), dims=dims, finite=True)
    check_tensor("gt", gt, ("V", "H", "W", "C"), dims=dims, device=render.device, finite=True)
    if not render.dtype.is_floating_point or not gt.dtype.is_floating_point:
        raise TypeError(f"render, gt: expected float images, got {render.dtype} and {gt.dtype}")
    if render.shape[-1] < 1:
        raise ValueError(f"render: expected at least one channel, got shape {list(render.shape)}")
    top_fraction = check_finite_float("top_fraction", top_fraction, minimum=0.0, strict=True)
    if top_fraction > 1.0:
        raise ValueError(f"top_fraction: expected a fraction in (0, 1], got {top_fraction}")
    v, h, w, _ = render.shape
    count = math.ceil(top_fraction * h * w)
    error = (render.double() - gt.double()).abs().mean(-1).reshape(v, h * w)
    order = torch.sort(-error, dim=1, stable=True).indices[:, :count]
    mask = torch.zeros(v, h * w, dtype=torch.bool, device=render.device)
    mask.scatter_(1, order, True)
    return mask.reshape(v, h, w)
