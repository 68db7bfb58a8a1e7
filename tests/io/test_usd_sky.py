"""The predicted sky in the USD export: a DomeLight whose lat-long PNG shows the sky the model renders."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.io import usd
from focusgs_warp.io.usd_sky import SKY, LatLongSky, latlong_directions, read_sky, sky_texture_path
from focusgs_warp.model.sky import Sky, sh_basis

pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom, UsdLux  # noqa: E402

_GAIN = 4.0


def _coordinate_sky() -> Sky:
    """A degree-1 sky whose pre-sigmoid colour is 4 x (world z, x, y): each channel reads back one coordinate."""
    c1 = float(sh_basis(torch.tensor([[0.0, 1.0, 0.0]]), 1)[0, 1])  # the Y1-1 basis value at +y, sqrt(3 / 4 pi)
    coeffs = torch.zeros(4, 3)
    coeffs[2, 0] = _GAIN / c1  # Y10 ~ z -> R
    coeffs[3, 1] = _GAIN / c1  # Y11 ~ x -> G
    coeffs[1, 2] = _GAIN / c1  # Y1-1 ~ y -> B
    return Sky(coeffs=coeffs, degree=1)


def _read_png(path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert bgr is not None and bgr.dtype == np.uint8, path
    return bgr[..., ::-1].astype(np.float64) / 255.0


def _exr_local_direction(x: int, y: int, width: int, height: int) -> np.ndarray:
    """OpenEXR's LatLongMap::direction of pixel (x, y): the dome's local frame (pole +Y), written from the spec."""
    lat = -math.pi * (y / (height - 1) - 0.5)
    lon = -2.0 * math.pi * (x / (width - 1) - 0.5)
    return np.array([math.sin(lon) * math.cos(lat), math.sin(lat), math.cos(lon) * math.cos(lat)])


def test_texture_and_light_transform_agree_with_the_sky(tmp_path, make_gaussians):
    """Each texel, read back from the PNG, is the sky's colour in the world direction that the authored light
    (texture spec + the prim's transform as USD computes it) shows it at."""
    width = 64
    path = usd.export_gaussians(make_gaussians(5), tmp_path / "scene.usdc", sky=_coordinate_sky(), sky_width=width)
    png = tmp_path / "scene_sky.png"
    assert sky_texture_path(path) == str(png) and png.is_file()
    image = _read_png(png)
    assert image.shape == (width // 2, width, 3)

    stage = Usd.Stage.Open(path)
    light = UsdLux.DomeLight(stage.GetPrimAtPath(SKY))
    assert light and light.GetTextureFormatAttr().Get() == UsdLux.Tokens.latlong
    asset = light.GetTextureFileAttr().Get()
    assert asset.path == "./scene_sky.png" and asset.resolvedPath == str(png)
    to_world = UsdGeom.Xformable(light.GetPrim()).ComputeLocalToWorldTransform(Usd.TimeCode.Default())

    # The world direction each texel's colour encodes (logit / gain, channels z, x, y).
    p = np.clip(image, 0.5 / 255, 1 - 0.5 / 255)
    z, x, y = np.moveaxis(np.log(p / (1 - p)) / _GAIN, -1, 0)
    recovered = np.stack([x, y, z], axis=-1)
    rng = np.random.default_rng(0)
    for px, py in [(0, 0), (width - 1, width // 2 - 1), (0, 10), (width // 2, 8)] + \
            [tuple(v) for v in rng.integers(0, [width, width // 2], size=(20, 2))]:
        local = _exr_local_direction(int(px), int(py), width, width // 2)
        world = np.array(to_world.TransformDir(Gf.Vec3d(*local)))
        np.testing.assert_allclose(recovered[py, px], world, atol=0.07, err_msg=f"pixel {(px, py)}")
    # The stated facts directly: the top row is the zenith (+Z up), the bottom row the nadir.
    assert (recovered[0, :, 2] > 0.93).all() and (recovered[-1, :, 2] < -0.93).all()


def test_latlong_directions_are_unit_and_span_the_sphere():
    d = latlong_directions(16)
    assert d.shape == (8, 16, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d[0, :, 2], 1.0, atol=1e-12)
    np.testing.assert_allclose(d[-1, :, 2], -1.0, atol=1e-12)


def test_stage_with_sky_validates_and_imports(tmp_path, make_gaussians):
    g = make_gaussians(7)
    path = usd.export_gaussians({"Base": g}, tmp_path / "s.usda", sky=_coordinate_sky(), sky_width=16)
    assert usd.validate_stage(path) == []
    parts = usd.import_gaussians(path)
    assert [p.rsplit("/", 1)[-1] for p in parts] == ["Base"] and parts["/World/Reconstruction/Base"].count == 7
    stage = Usd.Stage.Open(path)
    rotate = UsdGeom.Xformable(stage.GetPrimAtPath(SKY)).GetOrderedXformOps()
    assert [op.GetOpName() for op in rotate] == ["xformOp:rotateX"] and rotate[0].Get() == 90.0


def test_no_sky_writes_no_light(tmp_path, make_gaussians):
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "s.usdc")
    assert not Usd.Stage.Open(path).GetPrimAtPath(SKY)
    assert not (tmp_path / "s_sky.png").exists()


def test_bad_sky_arguments(tmp_path, make_gaussians):
    with pytest.raises(TypeError, match="sky: expected a focusgs_warp.model.sky.Sky, an io.usd_sky.LatLongSky"):
        usd.export_gaussians(make_gaussians(3), tmp_path / "s.usdc", sky=torch.zeros(4, 3))
    with pytest.raises(ValueError, match="width: expected an even texture width"):
        usd.export_gaussians(make_gaussians(3), tmp_path / "s.usdc", sky=_coordinate_sky(), sky_width=15)
    assert not (tmp_path / "s.usdc").exists()


def test_read_sky_gives_back_the_exported_colours(tmp_path, make_gaussians):
    """Export -> read_sky: the texture, looked up through the light's own transform, is the sky's colour."""
    sky = _coordinate_sky()
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "s.usdc", sky=sky, sky_width=128)
    read = read_sky(Usd.Stage.Open(path))
    assert isinstance(read, LatLongSky) and tuple(read.texture.shape) == (64, 128, 3)
    dirs = torch.randn(500, 3, generator=torch.Generator().manual_seed(1))
    dirs = torch.cat([dirs / dirs.norm(dim=-1, keepdim=True), torch.eye(3), -torch.eye(3)])
    torch.testing.assert_close(read.colour(dirs), sky.colour(dirs), atol=0.02, rtol=0)


def test_read_sky_without_a_light_or_its_texture(tmp_path, make_gaussians):
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "none.usdc")
    assert read_sky(Usd.Stage.Open(path)) is None
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "s.usdc", sky=_coordinate_sky(), sky_width=16)
    (tmp_path / "s_sky.png").unlink()
    with pytest.raises(ValueError, match=r"/World/Sky: its texture './s_sky.png' is missing"):
        read_sky(Usd.Stage.Open(path))


def test_sequence_carries_one_static_sky(tmp_path, make_gaussians):
    """A drive's stage gets the sky once (no time samples on the light); its frames still read back per time code."""
    sky = _coordinate_sky()
    frames = [make_gaussians(3, 1), make_gaussians(5, 2)]
    path = usd.export_gaussian_sequence(frames, tmp_path / "drive.usdc", sky=sky, sky_width=64)
    stage = Usd.Stage.Open(path)
    light = stage.GetPrimAtPath(SKY)
    assert light and all(a.GetNumTimeSamples() == 0 for a in light.GetAttributes())
    assert (tmp_path / "drive_sky.png").is_file()
    dirs = torch.cat([torch.eye(3), -torch.eye(3)])
    torch.testing.assert_close(read_sky(stage).colour(dirs), sky.colour(dirs), atol=0.03, rtol=0)
    assert [len(usd.import_gaussians(path, time_code=t)["/World/Reconstruction/Gaussians"].means) for t in (0, 1)] == [3, 5]


def test_sequence_bad_sky_writes_nothing(tmp_path, make_gaussians):
    with pytest.raises(TypeError, match="sky: expected a focusgs_warp.model.sky.Sky"):
        usd.export_gaussian_sequence([make_gaussians(3)], tmp_path / "d.usdc", sky="blue")
    assert not any(tmp_path.iterdir())


def test_to_gives_the_same_sky_on_the_device(tmp_path, make_gaussians):
    """``to(device)`` (what the viewer calls once) returns a new sky with the same colours, for both sky types."""
    sky = _coordinate_sky()
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "s.usdc", sky=sky, sky_width=32)
    read = read_sky(Usd.Stage.Open(path))
    dirs = torch.cat([torch.eye(3), -torch.eye(3)])
    for s in (sky, read):
        moved = s.to("cpu")
        assert type(moved) is type(s) and moved is not s
        torch.testing.assert_close(moved.colour(dirs), s.colour(dirs))
