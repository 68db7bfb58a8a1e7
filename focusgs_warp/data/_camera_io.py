"""Camera I/O shared by the nuScenes loaders (:mod:`focusgs_warp.data.omniscene`,
:mod:`focusgs_warp.data.nuscenes`) and :mod:`focusgs_warp.data.re10k`: JSON and image reading, view
resizing with exact intrinsics, rigid inverses and view stacking. Every error names its file.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from focusgs_warp.data.sample import Views

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def _read_json(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def read_image(path: Path) -> np.ndarray:
    """An RGB uint8 image [H, W, 3] read with OpenCV."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing image: {path}")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: not a readable image (corrupt or unknown format)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _check_resolution(resolution) -> tuple[int, int] | None:
    if resolution is None:
        return None
    if (not isinstance(resolution, (tuple, list)) or len(resolution) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in resolution)):
        raise ValueError(f"resolution: expected None or (height, width) positive ints, got {resolution!r}")
    return int(resolution[0]), int(resolution[1])


def resize_view(image: np.ndarray, K: np.ndarray, resolution: tuple[int, int] | None):
    """Resize an image [H, W, 3] to ``resolution`` (H', W') and scale the pixel intrinsics K [3, 3]
    by (W'/W, H'/H): exact for pixel centres at +0.5 (docs/conventions.md). None keeps the size."""
    h, w = image.shape[:2]
    if resolution is None or resolution == (h, w):
        return image, K
    sx, sy = resolution[1] / w, resolution[0] / h
    interp = cv2.INTER_AREA if sx < 1 and sy < 1 else cv2.INTER_LINEAR
    image = cv2.resize(image, (resolution[1], resolution[0]), interpolation=interp)
    K = np.diag([sx, sy, 1.0]) @ K
    return image, K


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _stack_views(views: list[dict], names: list[str]) -> Views:
    return Views(
        images=torch.from_numpy(np.stack([v["image"] for v in views])).float() / 255.0,
        Ks=torch.from_numpy(np.stack([v["K"] for v in views])).float(),
        viewmats=torch.from_numpy(np.stack([v["viewmat"] for v in views])).float(),
        names=names,
    )
