"""Tests for the procedural USD driving-scene generator."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from focusgs_warp.data import cli_scenes
from focusgs_warp.data.scene_gen import EgoPath, build_stage, generate_scene, read_ego_path


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return generate_scene(5, tmp_path_factory.mktemp("scene") / "s5.usda")


def test_same_seed_gives_byte_identical_files(tmp_path, scene_file):
    """Writing seed 5 again (through the CLI) reproduces the file byte for byte; seed 6 differs."""
    parser = argparse.ArgumentParser()
    cli_scenes.add_arguments(parser)
    assert cli_scenes.main(parser.parse_args(["--seed", "5", "--out", str(tmp_path / "again.usda")])) == 0
    first = open(scene_file, "rb").read()
    assert (tmp_path / "again.usda").read_bytes() == first
    other = generate_scene(6, tmp_path / "other.usda")
    assert open(other, "rb").read() != first
    assert len(first) < 1_000_000


def test_stage_metadata_and_ego_path(scene_file):
    """Z-up metres, a default prim, and an ego path along +y recorded in customLayerData."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(scene_file))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath().pathString == "/World"
    path = read_ego_path(stage)
    assert path.points.shape == (2, 3) and path.length > 60
    pos, fwd = path.pose(10.0)
    np.testing.assert_allclose(fwd, [0, 1, 0])
    np.testing.assert_allclose(pos, path.points[0] + [0, 10, 0])


def test_scene_content(scene_file):
    """Every element category exists, the triangle budget is a few thousand, and moving cars move."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(scene_file))
    for name in ("Ground", "Road", "Markings", "Kerbs", "Sidewalks", "Buildings", "Poles", "Signs", "Trees",
                 "Fences"):
        assert stage.GetPrimAtPath(f"/World/Static/{name}").IsA(UsdGeom.Mesh), name
    tris = stage.GetRootLayer().customLayerData["focusgs"]["triangleCount"]
    assert 1000 < tris < 8000
    cars = [p for p in stage.GetPrimAtPath("/World/Cars").GetChildren()]
    moving = [p for p in cars if UsdGeom.Xformable(p).GetOrderedXformOps()[0].GetAttr().GetNumTimeSamples() > 1]
    parked = len(cars) - len(moving)
    assert moving and parked >= 3
    op = UsdGeom.Xformable(moving[0]).GetOrderedXformOps()[0]
    assert op.Get(0.0) != op.Get(stage.GetEndTimeCode())


def test_ego_lane_is_clear(scene_file):
    """No car box overlaps the ego lane (|x - ego_x| < 1.2 m) at any of a few times."""
    from pxr import Usd

    from focusgs_warp.data.usd_mesh import load_usd_mesh

    stage = Usd.Stage.Open(str(scene_file))
    ego_x = read_ego_path(stage).points[0, 0]
    for t in (0.0, 60.0, 120.0):
        mesh = load_usd_mesh(stage, time=t)
        is_car = np.array(["/World/Cars/" in n for n in mesh.prim_names])[mesh.prim_paths]
        x = mesh.vertices.reshape(-1, 3, 3)[is_car][..., 0]
        assert not np.any(np.abs(x - ego_x) < 1.2)


def test_bad_arguments(tmp_path):
    """Bad seeds, output names and paths give errors naming the argument or file."""
    with pytest.raises(ValueError, match="seed"):
        build_stage(-1)
    with pytest.raises(ValueError, match="out_path"):
        generate_scene(0, tmp_path / "scene.obj")
    with pytest.raises(FileNotFoundError, match="nope.usda"):
        read_ego_path(tmp_path / "nope.usda")
    with pytest.raises(ValueError, match=r"s: expected"):
        EgoPath(points=np.array([[0.0, 0, 0], [0, 5, 0]]), speed=8.0).pose(6.0)
