"""USD cameras from OpenCV pinhole cameras (``UsdGeom.Camera``, exact intrinsics and pose conversion).

USD cameras look down -z with +y up; lens and filmback values are in tenths of a scene unit and only
their ratios matter for projection. For a W x H image and a chosen horizontal aperture A
(shared/reference/usd_and_ply.md section 2.4, checked against ``Gf.Camera``'s frustum):
focalLength = fx A / W, verticalAperture = A (H / W) (fx / fy), horizontalApertureOffset =
(W / 2 - cx) A / W, verticalApertureOffset = (cy - H / 2) verticalAperture / H; the pose is
``c2w_usd = c2w_opencv @ diag(1, -1, -1, 1)`` (Gf.Matrix4d is row-vector: the transpose is written).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor

HORIZONTAL_APERTURE = 20.955
"""Horizontal aperture written for every camera (USD's default, in tenths of a scene unit)."""
CAMERAS = "/World/Cameras"
OPENCV_TO_USD_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an OpenCV camera-to-world matrix gives the USD camera-to-world matrix."""


@dataclass
class Cameras:
    """V pinhole cameras of one image size (OpenCV convention, docs/conventions.md).

    Attributes:
        Ks: intrinsics in pixels, shape [V, 3, 3] (zero skew).
        viewmats: world-to-camera (OpenCV, column-vector), shape [V, 4, 4].
        width: image width W [px].
        height: image height H [px].
        names: one label per camera (made into valid prim names on export), length V or empty.
        near: near clipping distance [m].
        far: far clipping distance [m].
    """

    Ks: torch.Tensor
    viewmats: torch.Tensor
    width: int
    height: int
    names: list[str] = field(default_factory=list)
    near: float = 0.01
    far: float = 1000.0

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        check_tensor("Ks", self.Ks, ("V", 3, 3), dims=dims, finite=True)
        check_tensor("viewmats", self.viewmats, ("V", 4, 4), dims=dims, finite=True)
        check_positive_int("width", self.width)
        check_positive_int("height", self.height)
        if self.names and len(self.names) != dims["V"]:
            raise ValueError(f"names: expected {dims['V']} names, got {len(self.names)}")
        near = check_finite_float("near", self.near, minimum=0.0, strict=True)
        if check_finite_float("far", self.far) <= near:
            raise ValueError(f"far: expected a distance > near={near}, got {self.far}")
        k = self.Ks.detach().cpu().double()
        if bool((k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any()):
            raise ValueError("Ks: expected positive focal lengths fx = Ks[:, 0, 0] and fy = Ks[:, 1, 1]")
        if bool((k[:, 0, 1] != 0).any()):
            raise ValueError("Ks: skew Ks[:, 0, 1] must be 0 (USD cameras have no skew)")

    @property
    def count(self) -> int:
        return self.Ks.shape[0]

    @staticmethod
    def from_views(views, *, near: float = 0.01, far: float = 1000.0) -> "Cameras":
        """The cameras of a ``focusgs_warp.data.sample.Views``."""
        return Cameras(Ks=views.Ks, viewmats=views.viewmats, width=views.width, height=views.height,
                       names=list(views.names), near=near, far=far)


def camera_parameters(K: np.ndarray, width: int, height: int) -> dict[str, float]:
    """USD camera lens/filmback values reproducing pinhole intrinsics ``K`` [3, 3] for a W x H image.

    Exact for projection (checked against ``Gf.Camera``'s frustum): focalLength = fx A / W,
    verticalAperture = A (H / W) (fx / fy), offsets move the principal point off the centre.
    """
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    a = HORIZONTAL_APERTURE
    v_ap = a * (height / width) * (fx / fy)
    return {
        "focalLength": fx * a / width,
        "horizontalAperture": a,
        "verticalAperture": v_ap,
        "horizontalApertureOffset": (width / 2.0 - cx) * a / width,
        "verticalApertureOffset": (cy - height / 2.0) * v_ap / height,
    }


def usd_camera_to_world(viewmat_w2c: np.ndarray) -> np.ndarray:
    """USD camera-to-world [4, 4] (column-vector) from an OpenCV world-to-camera matrix [4, 4]."""
    return np.linalg.inv(np.asarray(viewmat_w2c, dtype=np.float64)) @ OPENCV_TO_USD_CAMERA


def prim_names(labels: Sequence[str], count: int, prefix: str) -> list[str]:
    """Unique valid prim names for ``labels`` (or ``prefix_<i>`` when none)."""
    from pxr import Tf

    out: list[str] = []
    for i in range(count):
        base = Tf.MakeValidIdentifier(labels[i]) if labels else f"{prefix}_{i:02d}"
        name, k = base, 1
        while name in out:
            name, k = f"{base}_{k}", k + 1
        out.append(name)
    return out


def write_cameras(stage, cameras: Cameras, names: list[str], time) -> None:
    """Author ``/World/Cameras/<name>`` for every camera at ``time`` (a Usd.TimeCode)."""
    from pxr import Gf, UsdGeom

    Ks = cameras.Ks.detach().cpu().double().numpy()
    w2c = cameras.viewmats.detach().cpu().double().numpy()
    UsdGeom.Scope.Define(stage, CAMERAS)
    for i, name in enumerate(names):
        cam = UsdGeom.Camera.Define(stage, f"{CAMERAS}/{name}")
        for attr, value in camera_parameters(Ks[i], cameras.width, cameras.height).items():
            cam.GetPrim().GetAttribute(attr).Set(value, time)
        cam.CreateProjectionAttr().Set(UsdGeom.Tokens.perspective)
        cam.CreateClippingRangeAttr().Set(Gf.Vec2f(cameras.near, cameras.far), time)
        op = cam.GetTransformOp() or cam.AddTransformOp()
        # Gf.Matrix4d is row-vector: pass the transpose of the column-vector matrix.
        op.Set(Gf.Matrix4d(usd_camera_to_world(w2c[i]).T.tolist()), time)
        if cameras.names:
            cam.GetPrim().SetCustomDataByKey("focusgs:name", cameras.names[i])
        cam.GetPrim().SetCustomDataByKey("focusgs:imageSize", Gf.Vec2i(cameras.width, cameras.height))


def sequence_cameras(cameras, count: int) -> list[Cameras]:
    """``count`` Cameras from None, one Cameras (static) or a list (one per frame, same names)."""
    if cameras is None:
        return []
    if isinstance(cameras, Cameras):
        return [cameras] * count
    cams = list(cameras)
    if len(cams) != count or not all(isinstance(c, Cameras) for c in cams):
        raise TypeError(f"cameras: expected a Cameras or a list of {count} Cameras (one per frame)")
    for i, c in enumerate(cams):
        if c.count != cams[0].count or list(c.names) != list(cams[0].names):
            raise ValueError(f"cameras[{i}]: expected the same count and names as cameras[0]")
    return cams


__all__ = ["CAMERAS", "Cameras", "HORIZONTAL_APERTURE", "OPENCV_TO_USD_CAMERA", "camera_parameters",
           "usd_camera_to_world"]
