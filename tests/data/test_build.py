"""Tests for the benchmark builder, its on-disk format, the Dataset and the pseudo depths."""

from __future__ import annotations

import argparse
import json
import os
import shutil

import numpy as np
import pytest
import torch

from focusgs_warp.data import cli_data
from focusgs_warp.data.build import build_dataset, view_names
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.pseudo_depth import (pseudo_metric_depth, pseudo_relative_disparity,
                                            relative_depth_from_disparity)
from focusgs_warp.data.sample import Sample
from focusgs_warp.data.scene_gen import generate_scene


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One 112x200 sample of one generated scene, built through the CLI."""
    root = tmp_path_factory.mktemp("bench")
    scene = generate_scene(11, root / "scenes" / "street11.usda")
    parser = argparse.ArgumentParser()
    cli_data.add_arguments(parser)
    args = parser.parse_args(["--scenes", scene, "--out", str(root / "data"), "--split", "val",
                              "--resolution", "112x200", "--samples-per-scene", "1", "--seed", "3", "--spp", "2",
                              "--no-progress"])
    assert cli_data.main(args) == 0
    return root, scene


def test_sample_structure(built):
    """A Sample with 6 inputs (= the last 6 targets) and 18 targets in Omni-Scene order, with all fields."""
    root, _ = built
    ds = BenchmarkDataset(root / "data", "val")
    assert len(ds) == 1 and ds.keys == ["street11_s000"]
    s = ds[0]
    assert isinstance(s, Sample)
    assert s.inputs.images.shape == (6, 112, 200, 3) and s.targets.images.shape == (18, 112, 200, 3)
    assert s.targets.names == view_names() and s.targets.names[:3] == ["CAM_FRONT@1", "CAM_FRONT@2",
                                                                         "CAM_FRONT_RIGHT@1"]
    assert s.inputs.names == [f"{c}@0" for c in ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                                  "CAM_BACK_LEFT", "CAM_BACK_RIGHT")]
    assert s.novel == [True] * 12 + [False] * 6
    assert torch.equal(s.inputs.images, s.targets.images[12:])
    assert torch.equal(s.inputs.depths, s.targets.depths[12:])
    assert s.pseudo_depth.shape == s.pseudo_conf.shape == (6, 112, 200)
    assert s.target_rel_depth.shape == (18, 112, 200)
    assert float(s.target_rel_depth.min()) == 0.0 and float(s.target_rel_depth.max()) == 1.0
    assert 0.3 < float((s.targets.depths > 0).float().mean()) < 0.97  # surfaces and sky both present
    # the key frame's LiDAR frame is the world: CAM_FRONT@0 sits 0.76 m ahead of it and looks along +y
    c2w = torch.linalg.inv(s.inputs.viewmats[0].double())
    assert c2w[1, 3].item() == pytest.approx(0.757, abs=1e-3) and c2w[1, 2].item() > 0.99
    manifest = json.loads((root / "data" / "val" / "manifest.json").read_text())
    assert manifest["resolution"] == [112, 200] and manifest["seed"] == 3 and manifest["scene_generator"]


def _agreement(views, a: int, b: int, viewmat_b=None) -> tuple[float, float]:
    """View a's surface pixels lifted with a's GT depth and projected into view b, at smooth places of b's
    depth map (bilinear inverse depth there is exact for planes): the fraction whose depth matches b's
    within 0.5 %, and the fraction that b sees *through* (b's depth > 2 % farther: impossible for a
    static scene, where b can only see the point or an occluder in front of it)."""
    h, w = views.height, views.width
    da, db = views.depths[a].double().numpy(), views.depths[b].double().numpy()
    Ka, Kb = views.Ks[a].double().numpy(), views.Ks[b].double().numpy()
    c2w_a = np.linalg.inv(views.viewmats[a].double().numpy())
    w2c_b = views.viewmats[b].double().numpy() if viewmat_b is None else viewmat_b
    v, u = np.mgrid[0:h, 0:w] + 0.5
    pc = np.stack([(u - Ka[0, 2]) / Ka[0, 0] * da, (v - Ka[1, 2]) / Ka[1, 1] * da, da], -1)[da > 0]
    pb = (pc @ c2w_a[:3, :3].T + c2w_a[:3, 3]) @ w2c_b[:3, :3].T + w2c_b[:3, 3]
    z = pb[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = Kb[0, 0] * pb[:, 0] / z + Kb[0, 2] - 0.5, Kb[1, 1] * pb[:, 1] / z + Kb[1, 2] - 0.5
    keep = (z > 0.5) & (x >= 0) & (x < w - 1) & (y >= 0) & (y < h - 1)
    x, y, z = x[keep], y[keep], z[keep]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    q = np.stack([db[y0, x0], db[y0, x0 + 1], db[y0 + 1, x0], db[y0 + 1, x0 + 1]])
    smooth = (q.min(0) > 0) & (q.max(0) < 1.05 * q.min(0))  # away from occlusion boundaries and sky
    inv = 1.0 / np.maximum(q, 1e-9)
    iz = (inv[0] * (1 - fx) + inv[1] * fx) * (1 - fy) + (inv[2] * (1 - fx) + inv[3] * fx) * fy
    assert smooth.sum() > 1000
    ratio = (iz * z)[smooth]  # point depth / target depth
    return float(np.mean(np.abs(ratio - 1.0) < 0.005)), float(np.mean(ratio < 1 / 1.02))


def test_input_points_reproject_onto_target_depth(built):
    """Input pixels lifted with GT depth land where each target's GT depth says (most pixels agree; the
    rest are occlusions and moving cars), and a wrong target pose clearly breaks the agreement."""
    root, _ = built
    t = BenchmarkDataset(root / "data", "val")[0].targets
    pairs = [(12, 0), (12, 1), (13, 2), (15, 6), (16, 9), (12, 14)]  # same camera across frames + neighbours
    scores = np.array([_agreement(t, a, b) for a, b in pairs])
    assert np.median(scores[:, 0]) > 0.9 and scores[:, 0].min() > 0.6, scores
    assert scores[:, 1].max() < 0.03, scores  # moving cars and edge sampling only
    wrong = _agreement(t, 12, 0, viewmat_b=t.viewmats[1].double().numpy())
    assert wrong[0] < np.median(scores[:, 0]) - 0.2 and wrong[1] > 0.1


def test_same_seed_gives_identical_files(built, tmp_path):
    """Rebuilding with the same scene and seed reproduces every file byte for byte."""
    root, scene = built
    build_dataset([scene], tmp_path, split="val", resolution="112x200", samples_per_scene=1, seed=3, spp=2,
                  progress=False)
    first, again = root / "data" / "val" / "street11_s000", tmp_path / "val" / "street11_s000"
    names = sorted(os.listdir(first))
    assert names == sorted(os.listdir(again)) and len(names) == 20
    for name in names:
        assert (first / name).read_bytes() == (again / name).read_bytes(), name


def test_corrupt_and_missing_files_name_the_file(built, tmp_path):
    """Truncated PNG, missing npz, corrupt JSON, missing manifest: each error names the file."""
    root, _ = built
    data = tmp_path / "data"
    shutil.copytree(root / "data", data)
    folder = data / "val" / "street11_s000"
    ds = BenchmarkDataset(data, "val")
    png = folder / "target_05.png"
    png.write_bytes(png.read_bytes()[:100])
    with pytest.raises(ValueError, match="target_05.png"):
        ds[0]
    shutil.copy(root / "data" / "val" / "street11_s000" / "target_05.png", png)
    (folder / "arrays.npz").unlink()
    with pytest.raises(FileNotFoundError, match="arrays.npz"):
        ds[0]
    (folder / "arrays.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="arrays.npz"):
        ds[0]
    (folder / "cameras.json").write_text("{broken")
    with pytest.raises(ValueError, match="cameras.json"):
        ds[0]
    (data / "val" / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        BenchmarkDataset(data, "val")
    with pytest.raises(ValueError, match="split"):
        BenchmarkDataset(data, "dev")
    with pytest.raises(FileNotFoundError, match="nope.usda"):
        build_dataset([tmp_path / "nope.usda"], tmp_path, split="val", resolution="112x200", samples_per_scene=1,
                      seed=0, progress=False)


def test_relative_depth_post_processing_matches_omni_scene():
    """ratio = min(max / (min + 0.001), 50), depth = 1 / max(disp, max / ratio), then min-max scaling."""
    disp = np.array([[1.0, 0.5], [0.1, 0.0]])
    np.testing.assert_allclose(relative_depth_from_disparity(disp), [[0, 1 / 49], [9 / 49, 1]], rtol=1e-6)
    disp = np.array([[4.0, 2.0], [1.0, 1.0]])  # ratio = 4 / 1.001: the far clamp sits at disparity 1.001
    depth = 1.0 / np.maximum(disp, 1.001)
    np.testing.assert_allclose(relative_depth_from_disparity(disp), (depth - 0.25) / (depth.max() - 0.25),
                               rtol=1e-6)
    with pytest.raises(ValueError, match="disparity"):
        relative_depth_from_disparity(np.zeros((2, 2)))


def test_pseudo_depths_are_seeded_and_monocular_like():
    """Pseudo metric depth is close to GT up to one scale, blurred at edges, with holes of zero confidence;
    disparity is an affine function of inverse depth that is 0 on sky; same seed -> same output."""
    gt = np.full((56, 100), 20.0, dtype=np.float32)
    gt[:, 40:60] = 5.0  # a near pole: two depth edges
    gt[:10] = 0.0  # sky
    d1, c1 = pseudo_metric_depth(gt, np.random.default_rng(4))
    d2, c2 = pseudo_metric_depth(gt, np.random.default_rng(4))
    assert np.array_equal(d1, d2) and np.array_equal(c1, c2)
    holes = (d1 == 0)
    assert 0 < holes.mean() < 0.1 and (c1[holes] == 0).all()
    ok = (gt > 0) & ~holes
    ratio = np.median(d1[ok] / gt[ok])
    assert 0.7 < ratio < 1.4
    assert np.mean(np.abs(d1[ok] / gt[ok] / ratio - 1) < 0.1) > 0.85
    edge = ok[:, 39] & ok[:, 40]
    assert (d1[edge, 39] < 0.95 * ratio * 20).any()  # blur pulls depth across the edge
    assert c1[15:, 40].mean() < c1[15:, 20].mean()  # less confident at edges
    assert (c1[:10][~holes[:10]] <= 0.05 + 1e-6).all()
    disp = pseudo_relative_disparity(gt, np.random.default_rng(5))
    assert (disp[:10] == 0).all() and disp[15:, 50].mean() > disp[15:, 10].mean() > 0
    with pytest.raises(ValueError, match="depth_gt"):
        pseudo_metric_depth(-gt, np.random.default_rng(0))
