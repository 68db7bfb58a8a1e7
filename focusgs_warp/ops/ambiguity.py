"""2D geometric ambiguity manifold (paper section "Geometric Ambiguity Localization").

Equations, exactly as the paper writes them (defaults: clip [0, 100] m, tau_g = 3, k = 3):

- ``Z = clip(depth, depth_range)``  (camera-z depth in metres, see ``docs/conventions.md``);
- ``D_x(x, y) = Z(x+1, y) - Z(x-1, y)`` and ``D_y(x, y) = Z(x, y+1) - Z(x, y-1)``: the kernels
  ``[-1, 0, 1]`` and ``[-1, 0, 1]^T`` applied as a cross-correlation (what ``cv2.filter2D`` does), no 1/2
  factor. A flipped (true) convolution only changes the sign of D_x, D_y; ``E`` is unaffected;
- ``E = sqrt(D_x^2 + D_y^2)``, ``O_b = E >= tau_g``;
- ``O_d(x, y) = 1`` iff some ``O_b(x+i, y+j) = 1`` with ``|i|, |j| <= r``, ``r = (k - 1) / 2``.

Border rule: the gradient replicates the edge pixel (``cv2.BORDER_REPLICATE``), so the image border never
fakes a discontinuity; the dilation ignores out-of-image pixels (``cv2.dilate``'s default). Views are
independent: the result for a view does not depend on the others in the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.runtime import init, stream_scope, wp_view


@dataclass(frozen=True)
class AmbiguityMask:
    """Result of :func:`ambiguity_mask`.

    Attributes:
        mask: ``[V, H, W]`` bool, the dilated manifold O_d.
        boundary: ``[V, H, W]`` bool, the strict boundary O_b = E >= tau_g.
        grad_mag: ``[V, H, W]`` float32, E in metres (per pixel step) of the clipped depth.
    """

    mask: torch.Tensor
    boundary: torch.Tensor
    grad_mag: torch.Tensor


def check_kernel_size(kernel_size) -> int:
    """An odd int >= 1 (the side of the square structuring element)."""
    check_positive_int("kernel_size", kernel_size, minimum=1)
    if kernel_size % 2 == 0:
        raise ValueError(f"kernel_size: expected an odd int >= 1 (a centred square window), got {kernel_size}")
    return kernel_size


def check_depth_range(depth_range) -> tuple[float, float]:
    if not isinstance(depth_range, (tuple, list)) or len(depth_range) != 2:
        raise TypeError(f"depth_range: expected a (min, max) pair, got {depth_range!r}")
    lo = check_finite_float("depth_range[0]", depth_range[0])
    hi = check_finite_float("depth_range[1]", depth_range[1])
    if not lo < hi:
        raise ValueError(f"depth_range: expected min < max, got ({lo}, {hi})")
    return lo, hi


def ambiguity_mask(
    depth: torch.Tensor,
    *,
    tau_g: float = 3.0,
    kernel_size: int = 3,
    depth_range: tuple[float, float] = (0.0, 100.0),
) -> AmbiguityMask:
    """Depth-discontinuity mask O_d of each view (module docstring gives the equations and borders).

    Args:
        depth: ``[V, H, W]`` float32 camera-z depth in metres, finite (NaN/inf raise ValueError).
        tau_g: gradient threshold in metres, >= 0.
        kernel_size: odd side ``k >= 1`` of the square dilation window (1 = no dilation).
        depth_range: ``(min, max)`` in metres, the clip applied before the gradient.

    Returns:
        :class:`AmbiguityMask` with ``mask``, ``boundary`` and ``grad_mag``, all ``[V, H, W]`` on
        ``depth``'s device.
    """
    check_tensor("depth", depth, ("V", "H", "W"), dtype=torch.float32, finite=True)
    tau_g = check_finite_float("tau_g", tau_g, minimum=0.0)
    check_kernel_size(kernel_size)
    lo, hi = check_depth_range(depth_range)
    depth = depth.contiguous()
    grad_mag = torch.empty_like(depth)
    boundary = torch.empty(depth.shape, dtype=torch.bool, device=depth.device)
    if depth.numel() == 0:
        return AmbiguityMask(mask=boundary.clone(), boundary=boundary, grad_mag=grad_mag)
    init()
    from focusgs_warp.kernels import ambiguity as k

    with stream_scope(depth.device):
        k.ambiguity_gradient_launch(wp_view(depth), lo, hi, tau_g, wp_view(grad_mag), wp_view(boundary))
    mask = dilate_mask(boundary, kernel_size=kernel_size) if kernel_size > 1 else boundary.clone()
    return AmbiguityMask(mask=mask, boundary=boundary, grad_mag=grad_mag)


def dilate_mask(mask: torch.Tensor, *, kernel_size: int = 3) -> torch.Tensor:
    """Square binary dilation of each view (out-of-image pixels ignored), as in ``cv2.dilate``.

    Args:
        mask: ``[V, H, W]`` bool.
        kernel_size: odd side ``k >= 1`` of the window; 1 returns a copy.

    Returns:
        ``[V, H, W]`` bool on ``mask``'s device.
    """
    check_tensor("mask", mask, ("V", "H", "W"), dtype=torch.bool)
    check_kernel_size(kernel_size)
    out = torch.empty_like(mask)
    if mask.numel() == 0 or kernel_size == 1:
        out.copy_(mask)
        return out
    init()
    from focusgs_warp.kernels import ambiguity as k

    mask = mask.contiguous()
    with stream_scope(mask.device):
        k.ambiguity_dilate_launch(wp_view(mask), (kernel_size - 1) // 2, wp_view(out))
    return out
