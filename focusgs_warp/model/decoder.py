"""The decoder: Gaussians -> images at some views (the rasterizer), shared by training, eval, the demo,
the viewer and the notebooks."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from focusgs_warp.data.sample import Views
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.ops import rasterize


@dataclass
class Render:
    """rgb [V, H, W, 3], accumulated depth, alpha and expected depth (depth / alpha, the rasterizer's "ED")
    [V, H, W] of one Gaussian set at some views."""

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
    expected_depth: torch.Tensor


def render(gaussians: Gaussians, views: Views, *, background=None, sky=None) -> Render:
    """Render ``gaussians`` at ``views`` (all views in one launch).

    ``background``: a colour [3] or [V, 3] behind the Gaussians (the rasterizer's; default black). ``sky``: a
    :class:`focusgs_warp.model.sky.Sky`, whose colour along each pixel's ray is added with weight ``1 - alpha``
    instead (not both).
    """
    if sky is not None and background is not None:
        raise ValueError("background, sky: expected at most one of them, got both")
    g = gaussians
    out = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, views.viewmats, views.Ks,
                    views.width, views.height, background=background, check_finite=False)
    rgb = out.rgb
    if sky is not None:
        rgb = rgb + (1.0 - out.alpha)[..., None] * sky.at(views).to(rgb.dtype)
    return Render(rgb=rgb, depth=out.depth, alpha=out.alpha, expected_depth=out.expected_depth)


__all__ = ["Render", "render"]
