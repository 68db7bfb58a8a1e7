"""Fill the holes of a pseudo-depth map (pixels with no measurement, value 0) before it places Gaussians.

Monocular depth networks and our Metric3D stand-in leave holes (depth 0). Used as they are, a hole puts its
pixel-aligned Gaussians on the camera centre and makes a fake depth edge around itself for the ambiguity
mask. :func:`fill_depth_holes` replaces each hole by the mean of the valid depths around it at the
finest scale where there are any (push-pull: weighted 2x2 sum pyramid down, nearest upsampling back),
so valid pixels keep their value exactly and a hole takes the depth of its surroundings.
:func:`window_range` gives the min and max of the valid depths in each pixel's k x k window (the depth span a
dilated mask pixel can reach; a depth-edge test).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from focusgs_warp.checks import check_tensor


def fill_depth_holes(depth: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Depth [V, H, W] with invalid pixels filled from their valid neighbourhood (module docstring).

    Args:
        depth: camera-z depth [m], [V, H, W].
        valid: bool [V, H, W], pixels that hold a measurement; None means ``depth > 0``.

    Returns:
        [V, H, W], equal to ``depth`` where ``valid``; a view with no valid pixel is returned unchanged.
    """
    check_tensor("depth", depth, ("V", "H", "W"))
    if valid is None:
        valid = depth > 0
    check_tensor("valid", valid, tuple(depth.shape), dtype=torch.bool)
    w = valid.to(depth.dtype)[:, None]
    d = torch.where(valid, depth, torch.zeros_like(depth))[:, None]
    pyramid = [(d, w)]
    while max(d.shape[-2:]) > 1:
        d = F.avg_pool2d(d, 2, ceil_mode=True) * 4
        w = F.avg_pool2d(w, 2, ceil_mode=True) * 4
        pyramid.append((d, w))
    d, w = pyramid[-1]
    filled = d / w.clamp_min(1e-12)
    for d, w in reversed(pyramid[:-1]):
        up = F.interpolate(filled, size=d.shape[-2:], mode="nearest")
        filled = torch.where(w > 0, d / w.clamp_min(1e-12), up)
    out = filled[:, 0]
    has_any = valid.flatten(1).any(1)[:, None, None]
    return torch.where(valid | ~has_any, depth, out)


def window_range(depth: torch.Tensor, valid: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Min and max of ``depth`` [V, H, W] over each pixel's k x k window, over ``valid`` pixels only (a pixel
    whose window holds no valid pixel keeps its own depth)."""
    if k % 2 != 1 or k < 1:
        raise ValueError(f"k: expected an odd window side >= 1, got {k}")
    inf = torch.tensor(float("inf"), dtype=depth.dtype)
    hi = F.max_pool2d(torch.where(valid, depth, -inf)[:, None], k, stride=1, padding=k // 2)[:, 0]
    lo = -F.max_pool2d(torch.where(valid, -depth, -inf)[:, None], k, stride=1, padding=k // 2)[:, 0]
    keep = torch.isfinite(hi) & torch.isfinite(lo)
    return torch.where(keep, lo, depth), torch.where(keep, hi, depth)


__all__ = ["fill_depth_holes", "window_range"]
