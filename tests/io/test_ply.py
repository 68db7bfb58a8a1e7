"""INRIA 3DGS PLY export/import: layout checked with plyfile and a numpy structured read."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
import torch

from focusgs_warp.io import ply
from focusgs_warp.model.gaussians import Gaussians

plyfile = pytest.importorskip("plyfile")

C0 = 0.28209479177387814
INRIA_ORDER = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
               "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def _gaussians(n: int, seed: int = 0, device="cpu") -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g) * 5.0,
        quats=torch.randn(n, 4, generator=g),  # raw, as a trainer holds them
        scales=torch.rand(n, 3, generator=g) * 0.2 + 0.01,
        opacities=torch.rand(n, generator=g) * 0.98 + 0.01,
        colors=torch.rand(n, 3, generator=g),
    ).to(device)


def test_round_trip(tmp_path, device):
    """export -> import gives the same Gaussians within float32 (quaternions normalised)."""
    g = _gaussians(64, 1, device)
    got = ply.import_ply(ply.export_ply(g, tmp_path / "g.ply"))
    g = g.to("cpu")
    torch.testing.assert_close(got.means, g.means, rtol=0, atol=1e-6)
    torch.testing.assert_close(got.quats, g.quats / g.quats.norm(dim=1, keepdim=True), rtol=0, atol=1e-6)
    torch.testing.assert_close(got.scales, g.scales, rtol=1e-5, atol=0)
    torch.testing.assert_close(got.opacities, g.opacities, rtol=0, atol=1e-6)
    torch.testing.assert_close(got.colors, g.colors, rtol=0, atol=1e-6)


def test_layout_read_by_plyfile(tmp_path):
    """plyfile sees one binary little-endian float32 vertex element in INRIA order and encodings."""
    g = _gaussians(10, 2)
    path = ply.export_ply(g, tmp_path / "g.ply")
    data = plyfile.PlyData.read(path)
    assert data.byte_order == "<" and not data.text
    assert [e.name for e in data.elements] == ["vertex"]
    v = data["vertex"]
    assert [p.name for p in v.properties] == INRIA_ORDER
    assert all(p.val_dtype == "f4" for p in v.properties)
    q = (g.quats / g.quats.norm(dim=1, keepdim=True)).numpy()
    np.testing.assert_allclose(np.stack([v[f"rot_{i}"] for i in range(4)], 1), q, atol=1e-7)  # w first
    np.testing.assert_allclose(v["opacity"], np.log(g.opacities.numpy() / (1 - g.opacities.numpy())), rtol=1e-5)
    np.testing.assert_allclose(np.stack([v[f"scale_{i}"] for i in range(3)], 1), np.log(g.scales.numpy()),
                               rtol=1e-6)
    np.testing.assert_allclose(np.stack([v[f"f_dc_{i}"] for i in range(3)], 1), (g.colors.numpy() - 0.5) / C0,
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.stack([v["nx"], v["ny"], v["nz"]], 1), 0.0)


def test_numpy_structured_read(tmp_path):
    """The body after ``end_header`` is exactly N records of 17 little-endian float32 values."""
    g = _gaussians(7, 3)
    raw = open(ply.export_ply(g, tmp_path / "g.ply"), "rb").read()
    header, body = raw.split(b"end_header\n", 1)
    assert header.startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 7\n")
    rows = np.frombuffer(body, dtype=np.dtype([(n, "<f4") for n in INRIA_ORDER]))
    assert len(rows) == 7
    np.testing.assert_array_equal(np.stack([rows["x"], rows["y"], rows["z"]], 1), g.means.numpy())


def _write_foreign(path, n: int, *, rest: int = 45, byte_order: str = "<", extra_element: bool = False):
    """An INRIA-style file written by plyfile: SH bands, raw quats, an extra uchar property."""
    rng = np.random.default_rng(0)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(rest)] + INRIA_ORDER[9:]
    rows = np.zeros(n, dtype=[(k, "f4") for k in names] + [("red", "u1")])
    for k in names:
        rows[k] = rng.normal(size=n)
    rows["rot_0"] += 3.0  # away from zero norm
    elements = [plyfile.PlyElement.describe(rows, "vertex")]
    if extra_element:
        cam = np.zeros(2, dtype=[("fx", "f8"), ("id", "i4")])
        elements.insert(0, plyfile.PlyElement.describe(cam, "camera"))
    plyfile.PlyData(elements, byte_order=byte_order).write(str(path))
    return rows


@pytest.mark.parametrize("byte_order,extra", [("<", False), (">", True)])
def test_import_foreign_file(tmp_path, byte_order, extra):
    """A degree-3 file (plyfile, either byte order, other elements) imports with the INRIA meanings."""
    rows = _write_foreign(tmp_path / "f.ply", 5, byte_order=byte_order, extra_element=extra)
    with pytest.warns(UserWarning, match="SH degree 3"):
        g = ply.import_ply(tmp_path / "f.ply")
    q = np.stack([rows[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    np.testing.assert_allclose(g.quats.numpy(), q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(g.opacities.numpy(), 1 / (1 + np.exp(-rows["opacity"].astype(np.float64))),
                               atol=1e-6)
    np.testing.assert_allclose(g.scales.numpy()[:, 1], np.exp(rows["scale_1"].astype(np.float64)), rtol=1e-6)
    dc = np.stack([rows[f"f_dc_{i}"] for i in range(3)], 1).astype(np.float64)
    np.testing.assert_allclose(g.colors.numpy(), np.clip(0.5 + C0 * dc, 0, 1), atol=1e-6)
    np.testing.assert_allclose(g.means.numpy()[:, 2], rows["z"], rtol=0, atol=0)


def test_opacity_must_be_open_interval(tmp_path):
    """Opacity 0 or 1 has no logit: a clear error, and nothing is written."""
    for value in (0.0, 1.0):
        g = _gaussians(4)
        g.opacities[2] = value
        with pytest.raises(ValueError, match=r"opacities: PLY stores logit.*rows \[2\]"):
            ply.export_ply(g, tmp_path / "g.ply")
    assert not os.listdir(tmp_path)


def test_bad_inputs(tmp_path):
    """Bad Gaussians and bad files raise errors naming the argument."""
    g = _gaussians(3)
    with pytest.raises(ValueError, match="path: expected a .ply"):
        ply.export_ply(g, tmp_path / "g.usdc")
    bad = g.map(lambda t: t.clone())
    bad.scales[0, 0] = 0.0
    with pytest.raises(ValueError, match="scales"):
        ply.export_ply(bad, tmp_path / "g.ply")
    with pytest.raises(ValueError, match="quats"):
        ply.export_ply(Gaussians(g.means, torch.zeros(3, 4), g.scales, g.opacities, g.colors), tmp_path / "g.ply")
    with pytest.raises(TypeError, match="gaussians"):
        ply.export_ply({"Base": g}, tmp_path / "g.ply")
    with pytest.raises(FileNotFoundError):
        ply.import_ply(tmp_path / "missing.ply")
    (tmp_path / "ascii.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(ValueError, match="only binary"):
        ply.import_ply(tmp_path / "ascii.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply")
    with pytest.raises(ValueError, match="not a PLY"):
        ply.import_ply(tmp_path / "junk.ply")
    good = ply.export_ply(_gaussians(4), tmp_path / "good.ply")
    (tmp_path / "cut.ply").write_bytes(open(good, "rb").read()[:-10])
    with pytest.raises(ValueError, match="truncated"):
        ply.import_ply(tmp_path / "cut.ply")
    pts = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(pts, "vertex")]).write(str(tmp_path / "pts.ply"))
    with pytest.raises(ValueError, match="missing properties"):
        ply.import_ply(tmp_path / "pts.ply")
    _write_foreign(tmp_path / "odd.ply", 2, rest=10)
    with pytest.raises(ValueError, match="10 f_rest"):
        ply.import_ply(tmp_path / "odd.ply")


def test_atomic_write_keeps_old_file(tmp_path, monkeypatch):
    """A failure mid-write leaves the previous file byte-identical and no temp file behind."""
    path = ply.export_ply(_gaussians(5), tmp_path / "g.ply")
    before = open(path, "rb").read()

    def broken(f, rows):
        f.write(rows.tobytes()[:13])
        raise OSError("disk full")

    monkeypatch.setattr(ply, "_write_rows", broken)
    with pytest.raises(OSError, match="disk full"):
        ply.export_ply(_gaussians(50, 9), path)
    assert open(path, "rb").read() == before
    assert os.listdir(tmp_path) == ["g.ply"]


def test_empty(tmp_path):
    """Zero Gaussians make a valid file that reads back empty."""
    empty = _gaussians(0)
    got = ply.import_ply(ply.export_ply(empty, tmp_path / "e.ply"))
    assert got.count == 0 and len(plyfile.PlyData.read(str(tmp_path / "e.ply"))["vertex"]) == 0


def test_saturated_logits_are_clamped_on_import_and_round_trip_through_usd(tmp_path):
    """Logits +-100 import as opacities in [eps, 1 - eps] (a warning), so PLY -> USD -> PLY -> import works."""
    from focusgs_warp.io import usd

    pytest.importorskip("pxr")
    rows = ply.gaussians_to_inria(_gaussians(3))
    rows["opacity"] = [100.0, -100.0, 0.0]
    src = tmp_path / "saturated.ply"
    with open(src, "wb") as f:
        f.write(ply._ply_header(rows.dtype, len(rows)))
        f.write(rows.tobytes())
    with pytest.warns(UserWarning, match=r"2 opacity logit\(s\) beyond .* rows \[0, 1\]"):
        g = ply.import_ply(src)
    assert 0.0 < float(g.opacities.min()) and float(g.opacities.max()) < 1.0
    assert g.opacities[2] == pytest.approx(0.5)
    usd.export_gaussians({"G": g}, str(tmp_path / "g.usda"))
    back = next(iter(usd.import_gaussians(str(tmp_path / "g.usda")).values()))
    ply.export_ply(back, tmp_path / "again.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # within the bounds now: no second clamp, no warning
        again = ply.import_ply(tmp_path / "again.ply")
    torch.testing.assert_close(again.opacities, g.opacities, rtol=1e-5, atol=1e-7)
