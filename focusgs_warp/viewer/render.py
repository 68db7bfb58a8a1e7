"""The panel that renders the browser's viewpoint through our rasterizer (``focusgs_warp.ops.rasterize``).

The browser reports its camera as viser does: camera-to-world ``wxyz`` / ``position`` in OpenCV axes
(+z forward, +y down), a vertical field of view and the viewport's aspect. That becomes one OpenCV
world-to-camera ``viewmat`` and a pinhole ``K`` with square pixels and a centred principal point, and
the visible Gaussians are rendered into RGB, depth or alpha, exactly as in training.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum

import numpy as np
import torch

from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.sky import ray_directions
from focusgs_warp.ops import rasterize


class RenderMode(str, Enum):
    """What the rasterizer panel shows."""

    RGB = "RGB"
    DEPTH = "depth"  # expected depth (camera z) [m], turbo colour map between its 2nd and 98th percentile
    ALPHA = "alpha"  # accumulated opacity, grey


def quat_wxyz_to_matrix(wxyz) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion (w, x, y, z) (normalised first)."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def panel_size(aspect: float, long_side: int) -> tuple[int, int]:
    """(width, height) [px] of a ``long_side`` render with the viewport's ``aspect`` (width / height)."""
    if not np.isfinite(aspect) or aspect <= 0:
        aspect = 16 / 9
    if aspect >= 1:
        return long_side, max(1, round(long_side / aspect))
    return max(1, round(long_side * aspect)), long_side


def viewer_camera(wxyz, position, fov_y: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV world-to-camera ``viewmat`` [4, 4] and ``K`` [3, 3] of a viser camera.

    Args:
        wxyz, position: camera-to-world rotation (w, x, y, z) and camera centre [m] (OpenCV axes).
        fov_y: vertical field of view [rad].
        width, height: render size [px].
    """
    c2w = np.eye(4)
    c2w[:3, :3] = quat_wxyz_to_matrix(wxyz)
    c2w[:3, 3] = np.asarray(position, dtype=np.float64)
    f = 0.5 * height / np.tan(0.5 * float(fov_y))
    K = np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])
    return np.linalg.inv(c2w), K


def colorize(rgb: torch.Tensor, alpha: torch.Tensor, expected_depth: torch.Tensor, mode: RenderMode) -> np.ndarray:
    """uint8 RGB [H, W, 3] of one rendered view (``rgb`` [H, W, 3], ``alpha`` and ``expected_depth`` [H, W]) in
    ``mode``."""
    import cv2

    if mode is RenderMode.RGB:
        return (rgb.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
    alpha = alpha.cpu().numpy()
    if mode is RenderMode.ALPHA:
        return np.repeat((np.clip(alpha, 0, 1) * 255).round().astype(np.uint8)[..., None], 3, axis=-1)
    depth = expected_depth.cpu().numpy()
    valid = alpha > 0.05
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    lo, hi = np.percentile(depth[valid], [2, 98])
    grey = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 - grey * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]  # near = red
    img[~valid] = 0
    return np.ascontiguousarray(img)


@dataclass
class Frame:
    """One rendered panel image and what it cost."""

    image: np.ndarray  # uint8 [H, W, 3]
    milliseconds: float
    count: int  # Gaussians rendered


def render_frame(gaussians: Gaussians | None, viewmat: np.ndarray, K: np.ndarray, width: int, height: int,
                 mode: RenderMode, *, device: torch.device, sky=None) -> Frame:
    """Render ``gaussians`` (on ``device``) from one camera; black where nothing covers a pixel.

    ``sky`` (anything with ``colour(dirs)``: ``model.sky.Sky``, ``io.usd_sky.LatLongSky``) is added behind the
    RGB image with weight ``1 - alpha``, as ``model.decoder.render`` does; depth and alpha ignore it."""
    start = time.perf_counter()
    count = 0 if gaussians is None else gaussians.count
    with_sky = sky is not None and mode is RenderMode.RGB
    if count == 0 and not with_sky:
        return Frame(np.zeros((height, width, 3), np.uint8), 0.0, 0)
    t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)[None]  # noqa: E731
    with torch.no_grad():
        if count:
            g = gaussians
            out = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, t(viewmat), t(K), width, height,
                            check_finite=False)
            rgb, alpha, depth = out.rgb[0], out.alpha[0], out.expected_depth[0]
        else:
            alpha = depth = torch.zeros(height, width, device=device)
            rgb = torch.zeros(height, width, 3, device=device)
        if with_sky:
            behind = sky.colour(ray_directions(t(K), t(viewmat), height, width)[0])
            rgb = rgb + (1.0 - alpha)[..., None] * behind.to(rgb.dtype)
        img = colorize(rgb, alpha, depth, mode)
    return Frame(img, 1000.0 * (time.perf_counter() - start), count)


__all__ = ["Frame", "RenderMode", "colorize", "panel_size", "quat_wxyz_to_matrix", "render_frame", "viewer_camera"]
