"""The predicted sky (``model.sky``) in a USD stage: a ``UsdLux.DomeLight`` with a lat-long texture.

A Gaussian export holds only the Gaussians; a model with a sky renders that sky behind them, so a viewer of the
stage alone would show black where the renders show sky. :func:`write_sky` bakes the sky into a 2N x N PNG
beside the stage (``<stem>_sky.png``, referenced by the relative asset path ``./<stem>_sky.png``) and authors
``/World/Sky``, a DomeLight with ``inputs:texture:format = latlong``.

Orientation. The DomeLight schema's texture follows OpenEXR's latitude-longitude map with the dome's pole on its
local +Y (OpenEXR ``LatLongMap``: pixel x runs from longitude +pi at the first column to -pi at the last,
pixel y from latitude +pi/2 at the first row to -pi/2 at the last; direction = (sin lon cos lat, sin lat,
cos lon cos lat)). Our stages are Z up, so the light gets ``xformOp:rotateX = 90``, which takes its local +Y to
world +Z; every renderer that applies the prim's transform then shows the texture the right way up. (The newer
``DomeLight_1`` with ``poleAxis`` would say the same without the rotation, but few renderers read it yet.)

The PNG holds the display values the renders composite (8-bit, the colour the model predicts, as the dataset's
images), not radiance in physical units.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from focusgs_warp.checks import check_positive_int

SKY = "/World/Sky"
DEFAULT_WIDTH = 512
"""Texture width (the height is half of it): 0.7 degrees a pixel, far finer than a degree-2 sky needs."""
DOME_ROTATE_X = 90.0
"""Degrees about X that take the dome's local +Y pole to the stage's +Z up axis."""


def latlong_directions(width: int) -> np.ndarray:
    """``[width // 2, width, 3]`` unit world directions (Z up) of the pixels of the dome's lat-long texture."""
    check_positive_int("width", width)
    if width % 2 or width < 4:
        raise ValueError(f"width: expected an even texture width >= 4 (the height is width / 2), got {width}")
    height = width // 2
    lat = -math.pi * (np.arange(height, dtype=np.float64) / (height - 1) - 0.5)
    lon = -2.0 * math.pi * (np.arange(width, dtype=np.float64) / (width - 1) - 0.5)
    lat, lon = np.meshgrid(lat, lon, indexing="ij")
    local = np.stack([np.sin(lon) * np.cos(lat), np.sin(lat), np.cos(lon) * np.cos(lat)], axis=-1)
    c, s = math.cos(math.radians(DOME_ROTATE_X)), math.sin(math.radians(DOME_ROTATE_X))
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return local @ rot_x.T


def sky_texture(sky, width: int = DEFAULT_WIDTH) -> np.ndarray:
    """``[width // 2, width, 3]`` uint8 RGB lat-long image of ``sky`` (a ``model.sky.Sky`` or a
    :class:`LatLongSky`: anything with ``colour(dirs)``)."""
    dirs = torch.from_numpy(latlong_directions(width)).float()
    with torch.no_grad():
        rgb = sky.colour(dirs).cpu().numpy()
    return np.round(rgb * 255.0).astype(np.uint8)


def sky_texture_path(usd_path) -> str:
    """Where :func:`write_sky` puts the texture of the stage written to ``usd_path``."""
    stem = os.path.splitext(os.path.abspath(os.fspath(usd_path)))[0]
    return stem + "_sky.png"


def write_sky(stage, sky, usd_path, *, width: int = DEFAULT_WIDTH) -> str:
    """Write the texture beside ``usd_path`` (atomically) and author ``/World/Sky`` on ``stage``; returns the
    texture's path. The stage itself is not saved here."""
    from pxr import Sdf, UsdGeom, UsdLux

    from focusgs_warp.atomic import write_png_atomic

    png = write_png_atomic(sky_texture_path(usd_path), sky_texture(sky, width))
    light = UsdLux.DomeLight.Define(stage, SKY)
    light.CreateTextureFileAttr().Set(Sdf.AssetPath("./" + os.path.basename(png)))
    light.CreateTextureFormatAttr().Set(UsdLux.Tokens.latlong)
    light.CreateIntensityAttr().Set(1.0)
    UsdGeom.Xformable(light.GetPrim()).AddRotateXOp().Set(DOME_ROTATE_X)
    return png


class LatLongSky:
    """A sky read back from a stage: a lat-long texture and the dome's orientation, with the ``colour(dirs)`` of
    ``model.sky.Sky`` (bilinear in the texture; its first and last columns are the same meridian, longitude +-pi),
    so the viewer composites either alike.

    Args:
        texture: ``[H, W, 3]`` float colour in [0, 1] (OpenEXR lat-long layout, W = 2 H).
        dome_to_world: ``[3, 3]`` rotation taking the dome's local directions (pole +Y) to world directions.
    """

    def __init__(self, texture: torch.Tensor, dome_to_world: torch.Tensor) -> None:
        if texture.dim() != 3 or texture.shape[-1] != 3 or texture.shape[0] < 2 or texture.shape[1] < 2:
            raise ValueError(f"texture: expected [H, W, 3] with H, W >= 2, got {list(texture.shape)}")
        if tuple(dome_to_world.shape) != (3, 3):
            raise ValueError(f"dome_to_world: expected a [3, 3] rotation, got {list(dome_to_world.shape)}")
        self.texture = texture.float()
        self.dome_to_world = dome_to_world.float()

    def to(self, device) -> "LatLongSky":
        """The same sky with its texture on ``device`` (the viewer moves it once, as it moves the Gaussians)."""
        return LatLongSky(self.texture.to(device), self.dome_to_world.to(device))

    def colour(self, dirs: torch.Tensor) -> torch.Tensor:
        """``[..., 3]`` colour of unit world directions ``dirs`` [..., 3] (the inverse of :func:`latlong_directions`)."""
        tex = self.texture.to(dirs.device)  # no copy when already there (see :meth:`to`)
        local = dirs.float() @ self.dome_to_world.to(dirs.device)  # world -> dome: R^T d, as a row vector d R
        h, w = tex.shape[:2]
        lat = torch.asin(local[..., 1].clamp(-1.0, 1.0))
        lon = torch.atan2(local[..., 0], local[..., 2])
        y = (0.5 - lat / math.pi) * (h - 1)
        x = (0.5 - lon / (2.0 * math.pi)) * (w - 1)
        y0 = y.floor().clamp(0, h - 2)
        x0 = x.floor().clamp(0, w - 2)
        fy, fx = (y - y0).clamp(0, 1)[..., None], (x - x0).clamp(0, 1)[..., None]
        y0, x0 = y0.long(), x0.long()
        top = tex[y0, x0] * (1 - fx) + tex[y0, x0 + 1] * fx
        bottom = tex[y0 + 1, x0] * (1 - fx) + tex[y0 + 1, x0 + 1] * fx
        return top * (1 - fy) + bottom * fy


def read_sky(stage):
    """The first lat-long ``UsdLux.DomeLight`` of ``stage`` as a :class:`LatLongSky`, or None when it has none.

    Raises ValueError naming the light and the file when its texture cannot be found or read."""
    import cv2
    from pxr import Usd, UsdGeom, UsdLux

    for prim in stage.Traverse():
        if not prim.IsA(UsdLux.DomeLight):
            continue
        light = UsdLux.DomeLight(prim)
        if light.GetTextureFormatAttr().Get() not in (UsdLux.Tokens.latlong, UsdLux.Tokens.automatic):
            continue
        asset = light.GetTextureFileAttr().Get()
        if asset is None or not asset.path:
            continue
        path = asset.resolvedPath
        image = cv2.imread(path, cv2.IMREAD_UNCHANGED) if path else None
        if image is None or image.ndim != 3 or image.shape[2] < 3:
            raise ValueError(f"{prim.GetPath()}: its texture {asset.path!r} is missing or not an RGB image "
                             f"(resolved to {path or 'nothing'!r})")
        scale = 1.0 / 255.0 if image.dtype == np.uint8 else 1.0 / 65535.0 if image.dtype == np.uint16 else 1.0
        texture = torch.from_numpy(np.ascontiguousarray(image[..., 2::-1]).astype(np.float32) * scale)
        m = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        rows = np.array([[m[i][j] for j in range(3)] for i in range(3)], dtype=np.float64)  # row-vector convention
        u, _, vt = np.linalg.svd(rows.T)  # column-vector linear part, scale and shear dropped
        return LatLongSky(texture, torch.from_numpy(u @ vt))
    return None


__all__ = ["SKY", "DEFAULT_WIDTH", "LatLongSky", "latlong_directions", "read_sky", "sky_texture", "sky_texture_path",
           "write_sky"]
