"""OpenUSD export/import: round trips, conversions (quaternions, SH, cameras), validation, atomicity."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from focusgs_warp.io import usd
from focusgs_warp.model.gaussians import Gaussians

pxr = pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom, UsdVol  # noqa: E402


def _assert_same(a: Gaussians, b: Gaussians) -> None:
    a, b = a.to("cpu"), b.to("cpu")
    torch.testing.assert_close(b.means, a.means.float(), rtol=0, atol=1e-6)
    qa = a.quats / a.quats.norm(dim=1, keepdim=True)
    torch.testing.assert_close(b.quats, qa.float(), rtol=0, atol=1e-6)
    torch.testing.assert_close(b.scales, a.scales.float(), rtol=1e-6, atol=0)
    torch.testing.assert_close(b.opacities, a.opacities.float(), rtol=0, atol=1e-7)
    torch.testing.assert_close(b.colors, a.colors.float(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("ext", [".usdc", ".usda", ".usd"])
def test_round_trip_parts(tmp_path, device, ext, make_gaussians):
    """Base and Completion come back as separate prims, equal within float32."""
    base, comp = make_gaussians(40, 1, device), make_gaussians(7, 2, device)
    path = usd.export_gaussians({"Base": base, "Completion": comp}, tmp_path / f"g{ext}")
    got = usd.import_gaussians(path)
    assert list(got) == ["/World/Reconstruction/Base", "/World/Reconstruction/Completion"]
    _assert_same(base, got["/World/Reconstruction/Base"])
    _assert_same(comp, got["/World/Reconstruction/Completion"])
    head = open(path, "rb").read(8)
    assert head.startswith(b"#usda") == (ext == ".usda")


def test_stage_metadata_and_layout(tmp_path, make_gaussians):
    """Z up, metres, defaultPrim /World, fields under one Xform, crate by default."""
    path = usd.export_gaussians(make_gaussians(3), tmp_path / "g.usdc")
    stage = Usd.Stage.Open(path)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert stage.GetPrimAtPath("/World/Reconstruction").IsA(UsdGeom.Xform)
    assert stage.GetPrimAtPath("/World/Reconstruction/Gaussians").IsA(UsdVol.ParticleField3DGaussianSplat)
    assert open(path, "rb").read(8) == b"PXR-USDC"


def test_quaternion_order(tmp_path, make_gaussians):
    """A 90 degree rotation about z (wxyz) is stored with real part cos 45 and rotates x to y."""
    g = make_gaussians(2)
    g.quats = torch.tensor([[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], [0.0, 1.0, 0.0, 0.0]])
    path = usd.export_gaussians(g, tmp_path / "q.usda")
    stage = Usd.Stage.Open(path)  # keep the stage alive while its prims are used
    prim = stage.GetPrimAtPath("/World/Reconstruction/Gaussians")
    q = UsdVol.ParticleField3DGaussianSplat(prim).GetOrientationsAttr().Get()
    assert q[0].GetReal() == pytest.approx(math.cos(math.pi / 4), abs=1e-7)
    assert tuple(q[0].GetImaginary()) == pytest.approx((0.0, 0.0, math.sin(math.pi / 4)), abs=1e-7)
    rotated = Gf.Rotation(Gf.Quatd(q[0].GetReal(), Gf.Vec3d(q[0].GetImaginary()))).TransformDir(Gf.Vec3d(1, 0, 0))
    assert tuple(rotated) == pytest.approx((0.0, 1.0, 0.0), abs=1e-6)
    assert q[1].GetReal() == 0.0 and tuple(q[1].GetImaginary()) == (1.0, 0.0, 0.0)


def test_sh_extent_and_linear_values(tmp_path, make_gaussians):
    """Degree 0 is authored, DC = (rgb - 0.5) / C0, extent = positions padded by 3 max-scale."""
    g = Gaussians(means=torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]), quats=torch.tensor([[1.0, 0, 0, 0]] * 2),
                  scales=torch.tensor([[0.1, 0.2, 0.3], [0.5, 0.01, 0.01]]), opacities=torch.tensor([0.25, 1.0]),
                  colors=torch.tensor([[0.5, 0.0, 1.0], [0.2, 0.4, 0.6]]))
    path = usd.export_gaussians(g, tmp_path / "e.usdc")
    stage = Usd.Stage.Open(path)  # keep the stage alive while its prims are used
    prim = stage.GetPrimAtPath("/World/Reconstruction/Gaussians")
    assert prim.GetAttribute("radiance:sphericalHarmonicsDegree").HasAuthoredValue()
    assert prim.GetAttribute("radiance:sphericalHarmonicsDegree").Get() == 0
    sh = np.asarray(prim.GetAttribute("radiance:sphericalHarmonicsCoefficients").Get())
    np.testing.assert_allclose(sh, (g.colors.numpy() - 0.5) / 0.28209479177387814, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(prim.GetAttribute("extent").Get()),
                               [[-0.9, -0.9, -0.9], [2.5, 3.5, 4.5]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(prim.GetAttribute("scales").Get()), g.scales.numpy())
    np.testing.assert_allclose(np.asarray(prim.GetAttribute("opacities").Get()), [0.25, 1.0])


def test_preview_points(tmp_path, make_gaussians):
    """Preview Points carry 2-sigma widths, per-vertex colour and opacity."""
    g = make_gaussians(6)
    path = usd.export_gaussians({"Base": g}, tmp_path / "p.usdc", preview_points=True)
    stage = Usd.Stage.Open(path)
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Preview/Base"))
    assert pts.GetWidthsInterpolation() == UsdGeom.Tokens.vertex
    assert pts.GetDisplayColorPrimvar().GetInterpolation() == UsdGeom.Tokens.vertex
    assert pts.GetDisplayOpacityPrimvar().GetInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_allclose(np.asarray(pts.GetWidthsAttr().Get()), 2 * g.scales.max(dim=1).values.numpy(),
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pts.GetDisplayColorPrimvar().Get()), g.colors.numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pts.GetDisplayOpacityPrimvar().Get()), g.opacities.numpy(), rtol=1e-6)


def test_time_samples_varying_lengths(tmp_path, make_gaussians, make_cameras):
    """Bins become time samples; counts vary per frame and samples of different length are held."""
    frames = [{"Base": make_gaussians(n, n), "Completion": make_gaussians(2, n + 10)} for n in (5, 7, 3)]
    path = usd.export_gaussian_sequence(frames, tmp_path / "s.usdc", time_codes=[10, 11, 12],
                                        time_codes_per_second=2.0, cameras=make_cameras(), preview_points=True)
    assert usd.sequence_time_codes(path) == [10.0, 11.0, 12.0]
    stage = Usd.Stage.Open(path)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (10, 12, 2)
    for t, frame in zip((10, 11, 12), frames):
        got = usd.import_gaussians(path, time_code=t)
        _assert_same(frame["Base"], got["/World/Reconstruction/Base"])
        _assert_same(frame["Completion"], got["/World/Reconstruction/Completion"])
    assert usd.import_gaussians(path, time_code=11.5)["/World/Reconstruction/Base"].count == 7
    _assert_same(frames[0]["Base"], usd.import_gaussians(path)["/World/Reconstruction/Base"])
    extent = stage.GetPrimAtPath("/World/Reconstruction/Base").GetAttribute("extent")
    assert extent.GetTimeSamples() == [10.0, 11.0, 12.0]


def test_sequence_bad_inputs(tmp_path, make_gaussians, make_cameras):
    """Sequences need matching part names, increasing time codes and one camera set per frame."""
    g, out = make_gaussians, tmp_path / "s.usdc"
    with pytest.raises(ValueError, match=r"frames\[1\]: part names"):
        usd.export_gaussian_sequence([{"Base": g(2)}, {"Other": g(2)}], out)
    with pytest.raises(ValueError, match="time_codes"):
        usd.export_gaussian_sequence([g(2), g(2)], out, time_codes=[1, 1])
    with pytest.raises(TypeError, match="cameras"):
        usd.export_gaussian_sequence([g(2), g(2)], out, cameras=[make_cameras()])
    with pytest.raises(TypeError, match="frames"):
        usd.export_gaussian_sequence(g(2), out)
    assert not os.listdir(tmp_path)


def test_atomic_write_keeps_old_file(tmp_path, monkeypatch, make_gaussians):
    """A failure mid-write leaves the previous file byte-identical and no temp file behind."""
    path = usd.export_gaussians(make_gaussians(5), tmp_path / "g.usdc")
    before = open(path, "rb").read()

    def broken_export(layer, tmp):
        with open(tmp, "wb") as f:
            f.write(b"PXR-USDC partial")
        raise OSError("disk full")

    monkeypatch.setattr(usd, "_export_layer", broken_export)
    with pytest.raises(OSError, match="disk full"):
        usd.export_gaussians(make_gaussians(50, 3), path)
    assert open(path, "rb").read() == before
    assert os.listdir(tmp_path) == ["g.usdc"]


def test_rewrite_is_reread(tmp_path, make_gaussians):
    """Importing after the file was replaced sees the new content (the layer registry is reloaded)."""
    path = usd.export_gaussians(make_gaussians(5), tmp_path / "g.usda")
    held = Usd.Stage.Open(path)  # keeps the old layer alive in this process
    usd.export_gaussians(make_gaussians(8, 4), path)
    assert usd.import_gaussians(path)["/World/Reconstruction/Gaussians"].count == 8
    del held


def test_half_attribute_fallback(tmp_path):
    """Fields authored in half precision (positionsh, ...) are read through the fallback."""
    path = tmp_path / "h.usda"
    path.write_text("""#usda 1.0
def ParticleField3DGaussianSplat "H"
{
    point3h[] positionsh = [(1, 2, 3), (0.5, -1, 4)]
    quath[] orientationsh = [(0, 0, 0, 2), (0, 1, 0, 0)]
    half3[] scalesh = [(0.25, 0.5, 1), (2, 2, 2)]
    half[] opacitiesh = [0.5, 0.25]
    uniform int radiance:sphericalHarmonicsDegree = 0
    half3[] radiance:sphericalHarmonicsCoefficientsh = [(0, 0, 0), (1, -1, 0)]
}
""")
    g = usd.import_gaussians(path)["/H"]
    torch.testing.assert_close(g.means, torch.tensor([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]]))
    # usda writes quaternions as (real, i, j, k): (0,0,0,2) is real 0, k 2 -> wxyz (0, 0, 0, 1).
    torch.testing.assert_close(g.quats, torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 0.0]]))
    torch.testing.assert_close(g.scales, torch.tensor([[0.25, 0.5, 1.0], [2.0, 2.0, 2.0]]))
    torch.testing.assert_close(g.opacities, torch.tensor([0.5, 0.25]))
    c0 = 0.28209479177387814
    torch.testing.assert_close(g.colors, torch.tensor([[0.5, 0.5, 0.5], [0.5 + c0, 0.5 - c0, 0.5]]))


def test_import_applies_similarity_transform(tmp_path, make_gaussians):
    """A field under a rotated, scaled, translated Xform imports in world space (covariances match)."""
    g = make_gaussians(6)
    path = usd.export_gaussians(g, tmp_path / "g.usdc")
    stage = Usd.Stage.Open(str(path))
    xf = UsdGeom.Xform(stage.GetPrimAtPath("/World/Reconstruction"))
    xf.AddTranslateOp().Set(Gf.Vec3d(1, -2, 3))
    xf.AddRotateXYZOp().Set(Gf.Vec3f(30, -20, 75))
    xf.AddScaleOp().Set(Gf.Vec3f(2.5))
    stage.GetRootLayer().Export(str(tmp_path / "moved.usdc"))
    got = usd.import_gaussians(tmp_path / "moved.usdc")["/World/Reconstruction/Gaussians"]
    m = np.asarray(xf.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))  # row-vector
    means = g.means.double().numpy() @ m[:3, :3] + m[3, :3]
    np.testing.assert_allclose(got.means.numpy(), means, atol=1e-5)

    def cov(q, s):
        w, x, y, z = q.double().unbind(-1)
        r = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).view(-1, 3, 3)
        return r @ torch.diag_embed(s.double() ** 2) @ r.transpose(1, 2)

    a = torch.from_numpy(m[:3, :3].T)
    torch.testing.assert_close(cov(got.quats, got.scales), a @ cov(g.quats, g.scales) @ a.T, atol=1e-5, rtol=1e-4)


def test_compose_stage(tmp_path, make_gaussians):
    """Scene and reconstruction are referenced side by side; a Y-up cm scene is brought to Z-up metres."""
    scene = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    UsdGeom.SetStageUpAxis(scene, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(scene, 0.01)
    root = UsdGeom.Xform.Define(scene, "/Root")
    scene.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(scene, "/Root/Tri")
    mesh.CreatePointsAttr([(0, 100, 0), (100, 0, 0), (0, 0, 100)])
    mesh.CreateFaceVertexCountsAttr([3])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2])
    mesh.CreateExtentAttr([(0, 0, 0), (100, 100, 100)])
    scene.Save()
    g = make_gaussians(4)
    recon = usd.export_gaussians({"Base": g}, tmp_path / "recon.usdc")
    out = usd.compose_stage(tmp_path / "scene.usda", recon, tmp_path / "both.usda",
                            reconstruction_offset=(20.0, 0.0, 0.0))
    assert "scene.usda" in open(out).read() and str(tmp_path) not in open(out).read()  # relative paths
    assert usd.validate_stage(out) == []
    got = usd.import_gaussians(out)
    np.testing.assert_allclose(got["/World/Reconstruction/Reconstruction/Base"].means.numpy(),
                               g.means.numpy() + [20.0, 0.0, 0.0], atol=1e-5)
    stage = Usd.Stage.Open(out)
    tri = stage.GetPrimAtPath("/World/Scene/Tri")
    m = np.asarray(UsdGeom.XformCache().GetLocalToWorldTransform(tri))
    up = np.array([0.0, 100.0, 0.0, 1.0]) @ m  # the scene's "up" point, 1 m above its origin
    np.testing.assert_allclose(up[:3], [0.0, 0.0, 1.0], atol=1e-9)


def test_bad_inputs(tmp_path, make_gaussians):
    """Bad paths, values and part names raise errors naming the argument."""
    g = make_gaussians(3)
    with pytest.raises(ValueError, match="path: expected a .usd"):
        usd.export_gaussians(g, tmp_path / "g.ply")
    bad = g.map(lambda t: t.clone())
    bad.opacities[0] = 1.5
    with pytest.raises(ValueError, match="opacities"):
        usd.export_gaussians(bad, tmp_path / "g.usdc")
    bad = g.map(lambda t: t.clone())
    bad.scales[1, 2] = -0.1
    with pytest.raises(ValueError, match="scales"):
        usd.export_gaussians(bad, tmp_path / "g.usdc")
    bad = g.map(lambda t: t.clone())
    bad.means[0, 0] = float("nan")
    with pytest.raises(ValueError, match="means"):
        usd.export_gaussians({"Base": bad}, tmp_path / "g.usdc")
    with pytest.raises(ValueError, match="quats"):
        usd.export_gaussians(Gaussians(g.means, torch.zeros(3, 4), g.scales, g.opacities, g.colors),
                             tmp_path / "g.usdc")
    with pytest.raises(ValueError, match="unbatched"):
        usd.export_gaussians(g.map(lambda t: t[None]), tmp_path / "g.usdc")
    with pytest.raises(ValueError, match="prim name"):
        usd.export_gaussians({"not valid!": g}, tmp_path / "g.usdc")
    with pytest.raises(TypeError, match="cameras"):
        usd.export_gaussians(g, tmp_path / "g.usdc", cameras=torch.eye(3))
    with pytest.raises(FileNotFoundError, match="path"):
        usd.import_gaussians(tmp_path / "missing.usdc")
    assert not os.listdir(tmp_path)


def test_higher_sh_degree_keeps_dc(tmp_path):
    """A degree-1 field imports its DC colour (coefficient 0 of each particle) and warns."""
    path = tmp_path / "sh1.usda"
    path.write_text("""#usda 1.0
def ParticleField3DGaussianSplat "S"
{
    point3f[] positions = [(0, 0, 0), (1, 1, 1)]
    uniform int radiance:sphericalHarmonicsDegree = 1
    float3[] radiance:sphericalHarmonicsCoefficients = [(1, 0, -1), (9, 9, 9), (9, 9, 9), (9, 9, 9),
                                                        (0, 0.5, 0), (9, 9, 9), (9, 9, 9), (9, 9, 9)]
}
""")
    with pytest.warns(UserWarning, match="SH degree 1"):
        g = usd.import_gaussians(path)["/S"]
    c0 = 0.28209479177387814
    torch.testing.assert_close(g.colors, torch.tensor([[0.5 + c0, 0.5, 0.5 - c0], [0.5, 0.5 + 0.5 * c0, 0.5]]))
    torch.testing.assert_close(g.quats, torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2))  # schema fallbacks
    torch.testing.assert_close(g.scales, torch.ones(2, 3))
    torch.testing.assert_close(g.opacities, torch.ones(2))
