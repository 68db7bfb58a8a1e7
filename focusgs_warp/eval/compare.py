"""``compare.png``: per novel view, ground truth | render | rendered depth | ambiguity mask, one row a view.

The mask column shows, for each novel view, where G_comp (or the volume Gaussians) render with alpha > 0.1
(orange) over the grey render: the query mask itself lives on the input views, so for a novel view this is
where completion acts. Depth is the expected depth, colour-mapped with a fixed near-far range per image.
"""

from __future__ import annotations

import numpy as np
import torch

from focusgs_warp.atomic import write_png_atomic
from focusgs_warp.data.sample import Sample
from focusgs_warp.model.decoder import render


def _depth_rgb(depth: torch.Tensor) -> np.ndarray:
    import cv2

    d = depth.detach().float().cpu().numpy()
    valid = d > 0
    lo, hi = (np.percentile(d[valid], 2), np.percentile(d[valid], 98)) if valid.any() else (0.0, 1.0)
    inv = np.clip((1.0 / np.maximum(d, 1e-3) - 1.0 / max(hi, 1e-3)) / (1.0 / max(lo, 1e-3) - 1.0 / max(hi, 1e-3)), 0, 1)
    img = cv2.applyColorMap((inv * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    img[~valid] = 0
    return img


def compare_image(recon, sample: Sample, *, views: list[int] | None = None) -> np.ndarray:
    """uint8 [rows*H, 4*W, 3]: for each target view in ``views`` (default: the novel ones) GT | render |
    depth | where the extra Gaussians act."""
    if views is None:
        views = [i for i, n in enumerate(sample.novel) if n] or list(range(sample.targets.count))
    targets = sample.targets.select(views)
    with torch.no_grad():
        full = recon.render(targets)
        extra = render(recon.extra, targets) if recon.extra is not None else None
    to8 = lambda x: (x.detach().float().clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)  # noqa: E731
    rows = []
    for i in range(len(views)):
        gt, rgb = to8(targets.images[i]), to8(full.rgb[i])
        grey = np.repeat(rgb.mean(-1, keepdims=True), 3, -1).astype(np.float32) * 0.6
        if extra is not None:
            act = (extra.alpha[i] > 0.1).cpu().numpy()
            grey[act] = 0.4 * grey[act] + 0.6 * np.array([255.0, 140.0, 0.0])
        rows.append(np.concatenate([gt, rgb, _depth_rgb(full.expected_depth[i]), grey.astype(np.uint8)], axis=1))
    return np.concatenate(rows, axis=0)


def save_compare(recon, sample: Sample, path: str, *, views: list[int] | None = None) -> str:
    """Write :func:`compare_image` as a PNG (atomically) and return the path."""
    return write_png_atomic(path, compare_image(recon, sample, views=views))


__all__ = ["compare_image", "save_compare"]
