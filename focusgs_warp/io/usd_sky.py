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
    """``[width // 2, width, 3]`` uint8 RGB lat-long image of ``sky`` (a ``model.sky.Sky``)."""
    dirs = torch.from_numpy(latlong_directions(width)).float().to(sky.coeffs.device)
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
    import cv2
    from pxr import Sdf, UsdGeom, UsdLux

    from focusgs_warp.atomic import write_bytes_atomic

    texture = sky_texture(sky, width)
    png = sky_texture_path(usd_path)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(texture[..., ::-1]))
    if not ok:
        raise RuntimeError(f"{png}: PNG encoding failed")
    write_bytes_atomic(png, buf.tobytes())
    light = UsdLux.DomeLight.Define(stage, SKY)
    light.CreateTextureFileAttr().Set(Sdf.AssetPath("./" + os.path.basename(png)))
    light.CreateTextureFormatAttr().Set(UsdLux.Tokens.latlong)
    light.CreateIntensityAttr().Set(1.0)
    UsdGeom.Xformable(light.GetPrim()).AddRotateXOp().Set(DOME_ROTATE_X)
    return png


__all__ = ["SKY", "DEFAULT_WIDTH", "latlong_directions", "sky_texture", "sky_texture_path", "write_sky"]
