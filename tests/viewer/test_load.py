"""Viewer scenes from USD / PLY files and from a model's Reconstruction; bad input gives one clear line."""

import numpy as np
import pytest
import torch
from synthetic import synthetic_scene
from tiny_model import tiny_config, tiny_sample

from focusgs_warp.io import Cameras, export_gaussians, export_ply
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.viewer.load import load_path, read_usd_cameras, scene_from_reconstruction
from focusgs_warp.viewer.scene import Part


def test_usd_parts_and_cameras_round_trip(tmp_path):
    src = synthetic_scene(with_volume=True)
    path = export_gaussians({"Base": src.parts[Part.BASE], "Completion": src.parts[Part.COMPLETION],
                             "Volume": src.parts[Part.VOLUME]}, tmp_path / "r.usdc", cameras=src.cameras)
    scene = load_path(path)
    assert list(scene.parts) == [Part.BASE, Part.COMPLETION, Part.VOLUME] and scene.title == "r.usdc"
    for part, g in src.parts.items():
        np.testing.assert_allclose(scene.parts[part].means.numpy(), g.means.numpy(), atol=1e-6)
        np.testing.assert_allclose(scene.parts[part].colors.numpy(), g.colors.numpy(), atol=1e-6)
    cams = scene.cameras
    assert (cams.width, cams.height, cams.names) == (64, 32, src.cameras.names)
    np.testing.assert_allclose(cams.viewmats.numpy(), src.cameras.viewmats.numpy(), atol=1e-5)
    np.testing.assert_allclose(cams.Ks.numpy(), src.cameras.Ks.numpy(), rtol=1e-5, atol=1e-4)
    assert scene.images is None and scene.segments is None and scene.queries is None


def test_usd_cameras_with_off_centre_principal_point_and_fx_ne_fy(tmp_path):
    cams = synthetic_scene().cameras
    Ks = cams.Ks.clone()
    Ks[:, 0, 0] *= 1.3
    Ks[:, 0, 2] += 3.0
    Ks[:, 1, 2] -= 2.0
    cams = Cameras(Ks=Ks, viewmats=cams.viewmats, width=cams.width, height=cams.height)
    path = export_gaussians(synthetic_scene().parts[Part.BASE], tmp_path / "c.usda", cameras=cams)
    back = read_usd_cameras(path)
    np.testing.assert_allclose(back.Ks.numpy(), Ks.numpy(), rtol=1e-5, atol=1e-4)
    assert back.names == [f"Camera_{i:02d}" for i in range(6)]


def test_other_prim_names_and_ply_are_one_unsplit_part(tmp_path):
    g = synthetic_scene().parts[Part.BASE]
    scene = load_path(export_gaussians(g, tmp_path / "g.usda"))  # prim "Gaussians"
    assert list(scene.parts) == [Part.OTHER] and scene.parts[Part.OTHER].count == g.count and scene.cameras is None
    scene = load_path(export_ply(g, tmp_path / "g.ply"))
    assert list(scene.parts) == [Part.OTHER]
    np.testing.assert_allclose(scene.parts[Part.OTHER].means.numpy(), g.means.numpy(), atol=1e-6)


def test_bad_files_name_the_path(tmp_path):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(tmp_path / "empty.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    stage.Save()
    with pytest.raises(ValueError, match=r"empty\.usda: no Gaussian prims"):
        load_path(tmp_path / "empty.usda")
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
              b"property float z\nend_header\n")
    (tmp_path / "mesh.ply").write_bytes(header + np.zeros(3, "<f4").tobytes())
    with pytest.raises(ValueError, match=r"mesh\.ply.*not an INRIA 3DGS PLY"):
        load_path(tmp_path / "mesh.ply")
    (tmp_path / "junk.usda").write_text("not usd\n")
    with pytest.raises(ValueError, match=r"junk\.usda'? (is not a readable USD file|: USD could not open it)"):
        load_path(tmp_path / "junk.usda")
    (tmp_path / "x.obj").write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match=r"x\.obj: expected a \.usd/\.usda/\.usdc"):
        load_path(tmp_path / "x.obj")
    with pytest.raises(FileNotFoundError, match="missing.usdc: no such file"):
        load_path(tmp_path / "missing.usdc")


def test_scene_from_a_reconstruction_has_parts_segments_and_queries():
    cfg = tiny_config("focusgs")
    sample = tiny_sample()
    with torch.no_grad():
        recon = FocusGS(cfg).eval()(sample)
    scene = scene_from_reconstruction(recon, sample, cfg, title="tiny")
    assert list(scene.parts) == [Part.BASE, Part.COMPLETION]
    assert scene.parts[Part.COMPLETION].count == cfg.completion.n_queries
    assert torch.equal(scene.queries, recon.anchors) and torch.equal(scene.images, sample.inputs.images)
    torch.testing.assert_close(scene.cameras.viewmats, sample.inputs.viewmats)
    assert int(recon.mask.sum()) > 0 and len(scene.segments) == int(recon.mask.sum())
    # each segment lies on the ray of a masked pixel: its ends project to the same pixel, at depth d -/+ Delta
    from focusgs_warp.geometry import project_points

    v0 = scene.segments[:, 0]
    uv, depth, _ = project_points(torch.cat([v0, scene.segments[:, 1]]), sample.inputs.Ks, sample.inputs.viewmats)
    s = len(v0)
    hits = [(uv[v, :s] - uv[v, s:]).norm(dim=-1) < 1e-2 for v in range(6)]
    assert bool(torch.stack(hits).any(0).all()), "segment ends do not share a pixel ray"
    thin = scene_from_reconstruction(recon, sample, cfg, max_segments=50)
    assert len(thin.segments) == 50


def test_usd_sky_and_a_reconstruction_sky_reach_the_scene(tmp_path):
    """The exported sky comes back as the scene's sky (a LatLongSky with the same colours); a missing
    texture is a warning and no sky; a model's sky reaches the scene on the CPU."""
    import dataclasses

    from focusgs_warp.io.usd_sky import LatLongSky
    from focusgs_warp.model.sky import SkyConfig

    cfg = dataclasses.replace(tiny_config("depth_init"), sky=SkyConfig())
    sample = tiny_sample()
    model = FocusGS(cfg).eval()
    with torch.no_grad():
        model.sky.mlp[-1].bias.copy_(torch.linspace(-1.0, 1.0, model.sky.mlp[-1].bias.numel()))
        recon = model(sample)
    scene = scene_from_reconstruction(recon, sample, cfg)
    assert scene.sky is not None and scene.sky.coeffs.device.type == "cpu"
    path = export_gaussians({"Base": recon.base}, tmp_path / "r.usdc", sky=recon.sky)
    loaded = load_path(path).sky
    dirs = torch.nn.functional.normalize(torch.randn(200, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    assert isinstance(loaded, LatLongSky)
    torch.testing.assert_close(loaded.colour(dirs), recon.sky.colour(dirs), atol=0.01, rtol=0)
    (tmp_path / "r_sky.png").unlink()
    with pytest.warns(UserWarning, match="the sky is left out: /World/Sky: its texture"):
        assert load_path(path).sky is None
