"""USD cameras: intrinsics and OpenCV-to-USD pose checked by projecting with Gf.Camera's frustum."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.io import usd
from focusgs_warp.io.usd_cameras import Cameras, camera_parameters

pytest.importorskip("pxr")
from pxr import Usd, UsdGeom  # noqa: E402


def _project_with_gf(camera_prim, points: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixels of world ``points`` [P, 3] through the USD camera's view and projection matrices."""
    frustum = UsdGeom.Camera(camera_prim).GetCamera(Usd.TimeCode.Default()).frustum
    m = np.asarray(frustum.ComputeViewMatrix()) @ np.asarray(frustum.ComputeProjectionMatrix())
    clip = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ m  # row-vector matrices
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) / 2 * width, (1 - ndc[:, 1]) / 2 * height], axis=1)


def test_intrinsics_and_pose_project_like_opencv(tmp_path, make_gaussians, make_cameras):
    """Gf.Camera's frustum projects world points to the pixels cv2.projectPoints gives (fx != fy)."""
    cams = make_cameras(2)
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "c.usda", cameras=cams)
    stage = Usd.Stage.Open(path)
    rng = np.random.default_rng(0)
    for i, name in enumerate(["CAM_0_0", "CAM_1_0"]):
        prim = stage.GetPrimAtPath(f"/World/Cameras/{name}")
        assert prim.GetCustomDataByKey("focusgs:name") == f"CAM_{i}@0"
        w2c = cams.viewmats[i].double().numpy()
        cam_pts = np.stack([rng.uniform(-2, 2, 20), rng.uniform(-1.5, 1.5, 20), rng.uniform(1, 9, 20)], 1)
        world = (cam_pts - w2c[:3, 3]) @ w2c[:3, :3]  # R^T (x - t)
        rvec = cv2.Rodrigues(w2c[:3, :3])[0]
        uv_cv = cv2.projectPoints(world, rvec, w2c[:3, 3], cams.Ks[i].double().numpy(), None)[0][:, 0]
        np.testing.assert_allclose(_project_with_gf(prim, world, cams.width, cams.height), uv_cv, atol=1e-3)
        frustum = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode.Default()).frustum
        np.testing.assert_allclose(np.asarray(frustum.GetPosition()), -w2c[:3, :3].T @ w2c[:3, 3], atol=1e-6)
        np.testing.assert_allclose(np.asarray(frustum.ComputeViewDirection()), w2c[2, :3], atol=1e-6)  # +z_cv
        np.testing.assert_allclose(np.asarray(frustum.ComputeUpVector()), -w2c[1, :3], atol=1e-6)  # -y_cv
        near_far = UsdGeom.Camera(prim).GetClippingRangeAttr().Get()
        assert tuple(near_far) == pytest.approx((0.1, 500.0))


def test_time_sampled_cameras(tmp_path, make_gaussians, make_cameras):
    """A moving rig: per-frame camera poses become time samples of the camera transform."""
    a, b = make_cameras(2), make_cameras(2)
    b.viewmats[:, :3, 3] += torch.tensor([0.0, 0.0, -3.0])  # the rig moves 3 m forward along camera z
    path = usd.export_gaussian_sequence([make_gaussians(2), make_gaussians(3)], tmp_path / "s.usdc",
                                        cameras=[a, b])
    stage = Usd.Stage.Open(path)
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Cameras/CAM_0_0"))
    assert cam.GetPrim().GetAttribute("xformOp:transform").GetTimeSamples() == [0.0, 1.0]
    p0 = np.asarray(cam.GetCamera(Usd.TimeCode(0)).frustum.GetPosition())
    p1 = np.asarray(cam.GetCamera(Usd.TimeCode(1)).frustum.GetPosition())
    np.testing.assert_allclose(np.linalg.norm(p1 - p0), 3.0, atol=1e-5)


def test_parameter_formulas():
    """Offsets vanish for a centred principal point and grow as it moves up-left; square-pixel aspect."""
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    p = camera_parameters(K, 640, 480)
    assert p["horizontalApertureOffset"] == 0 and p["verticalApertureOffset"] == 0
    assert p["horizontalAperture"] / p["verticalAperture"] == pytest.approx(640 / 480)
    assert p["focalLength"] == pytest.approx(800 * 20.955 / 640)
    K[0, 2], K[1, 2] = 300, 260
    p = camera_parameters(K, 640, 480)
    assert p["horizontalApertureOffset"] > 0 and p["verticalApertureOffset"] > 0


def test_from_views_and_bad_inputs():
    """Cameras validates intrinsics, sizes and names with errors naming the argument."""
    Ks, w2c = torch.eye(3)[None] * 100, torch.eye(4)[None]
    Ks[0, 2, 2] = 1.0

    class _Views:
        width, height, names = 8, 6, ["front"]

    views = _Views()
    views.Ks, views.viewmats = Ks, w2c
    assert Cameras.from_views(views, near=0.5).count == 1
    skew = Ks.clone()
    skew[0, 0, 1] = 0.5
    with pytest.raises(ValueError, match="skew"):
        Cameras(Ks=skew, viewmats=w2c, width=4, height=4)
    with pytest.raises(ValueError, match="names"):
        Cameras(Ks=Ks, viewmats=w2c, width=4, height=4, names=["a", "b"])
    with pytest.raises(ValueError, match="focal"):
        Cameras(Ks=-Ks, viewmats=w2c, width=4, height=4)
    with pytest.raises(ValueError, match="far"):
        Cameras(Ks=Ks, viewmats=w2c, width=4, height=4, near=2.0, far=1.0)
    with pytest.raises(ValueError, match="width"):
        Cameras(Ks=Ks, viewmats=w2c, width=0, height=4)
    with pytest.raises(ValueError, match="viewmats"):
        Cameras(Ks=Ks, viewmats=torch.eye(4)[None].repeat(2, 1, 1), width=4, height=4)
