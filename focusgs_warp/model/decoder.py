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


def render(gaussians: Gaussians, views: Views, *, background=None) -> Render:
    """Render ``gaussians`` at ``views`` (all views in one launch)."""
    g = gaussians
    out = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, views.viewmats, views.Ks,
                    views.width, views.height, background=background, check_finite=False)
    return Render(rgb=out.rgb, depth=out.depth, alpha=out.alpha, expected_depth=out.expected_depth)


__all__ = ["Render", "render"]
