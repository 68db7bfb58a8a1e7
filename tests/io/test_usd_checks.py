"""Stage validation: stock UsdValidation plus our ParticleField checks, on good and broken stages."""

from __future__ import annotations

import pytest

from focusgs_warp.io import usd
from focusgs_warp.io.usd_checks import validate_stage

pytest.importorskip("pxr")
from pxr import Usd  # noqa: E402


def test_validators_pass_on_exports(tmp_path, make_gaussians, make_cameras):
    """Stock UsdValidation and our checks find nothing in our static and sequence exports."""
    parts = {"Base": make_gaussians(9), "Completion": make_gaussians(0)}
    a = usd.export_gaussians(parts, tmp_path / "a.usdc", cameras=make_cameras(), preview_points=True)
    b = usd.export_gaussian_sequence([make_gaussians(4, 1), make_gaussians(6, 2)], tmp_path / "b.usda",
                                     cameras=[make_cameras(), make_cameras()], preview_points=True)
    assert usd.validate_stage(a) == []
    assert usd.validate_stage(b, strict=True) == []


BROKEN = """#usda 1.0
def Xform "World"
{
    def ParticleField3DGaussianSplat "Bad"
    {
        point3f[] positions = [(0, 0, 0), (1, nan, 0)]
        quatf[] orientations = [(1, 0, 0, 0), (2, 0, 0, 0)]
        float3[] scales = [(0.1, 0.1, 0.1), (-0.1, 0.1, 0.1)]
        float[] opacities = [1.5]
        half[] opacitiesh = [0.5, 0.5]
        float3[] radiance:sphericalHarmonicsCoefficients = [(0, 0, 0)]
    }
    def ParticleField3DGaussianSplat "Outside"
    {
        point3f[] positions = [(5, 0, 0)]
        uniform int radiance:sphericalHarmonicsDegree = 0
        float3[] radiance:sphericalHarmonicsCoefficients = [(0, 0, 0)]
        float3[] extent = [(-1, -1, -1), (1, 1, 1)]
    }
}
"""


def test_checks_catch_broken_stage(tmp_path):
    """A hand-written broken stage: every defect is reported, strict mode raises."""
    path = tmp_path / "broken.usda"
    path.write_text(BROKEN)
    problems = usd.validate_stage(path)
    text = "\n".join(problems)
    for needle in ("MissingUpAxisMetadata", "MissingMetersPerUnitMetadata", "MissingDefaultPrim",
                   "sphericalHarmonicsDegree is not authored", "both opacities and opacitiesh",
                   "opacities has 1 elements, expected 2", "sphericalHarmonicsCoefficients has 1 elements, expected 32",
                   "positions contains NaN", "not unit quaternions", "scales must be > 0",
                   "opacities must lie in [0, 1]", "/World/Bad: extent is not authored",
                   "/World/Outside: extent does not contain every position"):
        assert needle in text, needle
    assert not any(p.startswith("/World/Outside") and "extent" not in p for p in problems)
    with pytest.raises(ValueError, match="invalid USD stage"):
        usd.validate_stage(path, strict=True)


def test_stage_object_and_stock_toggle(tmp_path, make_gaussians):
    """A Usd.Stage is accepted; stock=False skips the registry validators (our checks still run)."""
    stage = Usd.Stage.CreateInMemory()
    assert any("MissingDefaultPrim" in p for p in validate_stage(stage))
    assert validate_stage(stage, stock=False) == []
    path = usd.export_gaussians(make_gaussians(4), tmp_path / "g.usdc")
    assert validate_stage(Usd.Stage.Open(path)) == []
    with pytest.raises(TypeError, match="path_or_stage"):
        validate_stage(3)


def test_half_field_passes_with_half_tolerance(tmp_path):
    """Half-precision unit quaternions (rounded to 11 bits) are not flagged; float ones must be tighter."""
    text = """#usda 1.0
def ParticleField3DGaussianSplat "H"
{
    point3h[] positionsh = [(0, 0, 0)]
    quath[] orientationsh = [(0.578, 0.578, 0.578, 0)]
    uniform int radiance:sphericalHarmonicsDegree = 0
    half3[] radiance:sphericalHarmonicsCoefficientsh = [(0, 0, 0)]
    float3[] extent = [(-1, -1, -1), (1, 1, 1)]
}
"""
    (tmp_path / "h.usda").write_text(text)
    assert validate_stage(tmp_path / "h.usda", stock=False) == []
    (tmp_path / "f.usda").write_text(text.replace("quath[] orientationsh", "quatf[] orientations"))
    assert any("not unit quaternions" in p for p in validate_stage(tmp_path / "f.usda", stock=False))
