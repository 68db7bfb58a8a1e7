"""ambiguity_*: depth-gradient boundary detection and square binary dilation (paper "2D Geometric Ambiguity
Manifold").

Pure Warp; the torch boundary is ``focusgs_warp.ops.ambiguity``. Non-differentiable (thresholds and
binary masks), so the module is compiled without adjoints.

Border rules (documented in ``focusgs_warp.ops.ambiguity``):
- gradient: replicate border (``cv2.BORDER_REPLICATE``): a neighbour outside the image reads the nearest
  edge pixel, so the outermost column's D_x is ``Z(x+1) - Z(x)`` or ``Z(x) - Z(x-1)``;
- dilation: pixels outside the image are ignored (never boundary), as ``cv2.dilate``'s default border.

float32 only (depth maps are float32), so the kernels are not generic; each takes two or three arrays, so no
struct. Launchers: one per kernel, ``<kernel>_launch``.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def ambiguity_clipped(depth: wp.array3d[wp.float32], v: int, y: int, x: int, lo: float, hi: float) -> float:
    """Depth at (v, y, x) with replicate-border indexing, clipped to [lo, hi]."""
    h = depth.shape[1]
    w = depth.shape[2]
    yc = wp.clamp(y, 0, h - 1)
    xc = wp.clamp(x, 0, w - 1)
    return wp.clamp(depth[v, yc, xc], lo, hi)


@wp.kernel
def ambiguity_gradient(
    depth: wp.array3d[wp.float32],
    lo: float,
    hi: float,
    tau_g: float,
    # outputs
    grad_mag: wp.array3d[wp.float32],
    boundary: wp.array3d[wp.bool],
):
    """E = sqrt(D_x^2 + D_y^2) with D_x = Z(x+1) - Z(x-1), D_y = Z(y+1) - Z(y-1); boundary = E >= tau_g."""
    v, y, x = wp.tid()
    dx = ambiguity_clipped(depth, v, y, x + 1, lo, hi) - ambiguity_clipped(depth, v, y, x - 1, lo, hi)
    dy = ambiguity_clipped(depth, v, y + 1, x, lo, hi) - ambiguity_clipped(depth, v, y - 1, x, lo, hi)
    e = wp.sqrt(dx * dx + dy * dy)
    grad_mag[v, y, x] = e
    boundary[v, y, x] = e >= tau_g


@wp.kernel
def ambiguity_dilate(
    mask: wp.array3d[wp.bool],
    radius: int,
    # outputs
    dilated: wp.array3d[wp.bool],
):
    """dilated(v, y, x) = any mask(v, y+i, x+j) for |i|, |j| <= radius, out-of-image pixels ignored."""
    v, y, x = wp.tid()
    h = mask.shape[1]
    w = mask.shape[2]
    y0 = wp.max(y - radius, 0)
    y1 = wp.min(y + radius, h - 1)
    x0 = wp.max(x - radius, 0)
    x1 = wp.min(x + radius, w - 1)
    hit = bool(False)
    for yy in range(y0, y1 + 1):
        for xx in range(x0, x1 + 1):
            if mask[v, yy, xx]:
                hit = True
                break
        if hit:
            break
    dilated[v, y, x] = hit


def ambiguity_gradient_launch(depth: wp.array, lo: float, hi: float, tau_g: float,
                              grad_mag: wp.array, boundary: wp.array) -> None:
    """Launch :func:`ambiguity_gradient` over ``depth``'s [V, H, W] grid on its device."""
    if depth.size:
        wp.launch(ambiguity_gradient, dim=depth.shape, inputs=[depth, float(lo), float(hi), float(tau_g)],
                  outputs=[grad_mag, boundary], device=depth.device)


def ambiguity_dilate_launch(mask: wp.array, radius: int, dilated: wp.array) -> None:
    """Launch :func:`ambiguity_dilate` (square window of side 2 * radius + 1) on ``mask``'s device."""
    if mask.size:
        wp.launch(ambiguity_dilate, dim=mask.shape, inputs=[mask, int(radius)], outputs=[dilated],
                  device=mask.device)
