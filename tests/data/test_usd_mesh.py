"""Tests for the USD mesh reader on small hand-written stages."""

from __future__ import annotations

import numpy as np
import pytest

from focusgs_warp.data.usd_mesh import DEFAULT_COLOR, fan_triangulate, load_usd_mesh

HEADER = '#usda 1.0\n(\n    upAxis = "{up}"\n    metersPerUnit = {mpu}\n)\n'


def _stage(tmp_path, body: str, *, up: str = "Z", mpu: float = 1.0, name: str = "s.usda") -> str:
    path = tmp_path / name
    path.write_text(HEADER.format(up=up, mpu=mpu) + body)
    return str(path)


QUAD = """
def Mesh "Quad" (prepend apiSchemas = ["MaterialBindingAPI"])
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    {extra}
}}
"""


def test_fan_triangulation_of_ngons_and_holes():
    """A quad -> 2 fan triangles, a pentagon -> 3; holes and degenerate faces are dropped."""
    corners, faces = fan_triangulate(np.array([4, 5, 2, 3]), np.arange(14), holes=[3])
    np.testing.assert_array_equal(corners, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [4, 7, 8]])
    np.testing.assert_array_equal(faces, [0, 0, 1, 1, 1])
    with pytest.raises(ValueError, match="faceVertexIndices"):
        fan_triangulate(np.array([4]), np.arange(3))


def test_quad_positions_and_winding(tmp_path):
    """The quad is split along its 0-2 diagonal, keeping counter-clockwise winding (+z normal)."""
    mesh = load_usd_mesh(_stage(tmp_path, QUAD.format(extra="")))
    tri = mesh.vertices.reshape(-1, 3, 3)
    np.testing.assert_allclose(tri, [[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]]])
    np.testing.assert_array_equal(mesh.triangles, [[0, 1, 2], [3, 4, 5]])
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (normals[:, 2] > 0).all()
    np.testing.assert_allclose(mesh.corner_colors, np.tile(DEFAULT_COLOR, (6, 1)))
    assert mesh.prim_names == ["/Quad"] and (mesh.texture_kinds == 0).all()


def test_nested_transforms_and_mirroring(tmp_path):
    """Parent translate + child scale compose; a mirroring scale flips the winding back to +z."""
    body = """
def Xform "Parent" {
    double3 xformOp:translate = (10, 0, 5)
    uniform token[] xformOpOrder = ["xformOp:translate"]
    def Xform "Child" {
        double3 xformOp:scale = (-2, 2, 2)
        uniform token[] xformOpOrder = ["xformOp:scale"]
""" + QUAD.format(extra="") + "}\n}\n"
    mesh = load_usd_mesh(_stage(tmp_path, body))
    tri = mesh.vertices.reshape(-1, 3, 3)
    np.testing.assert_allclose(tri.reshape(-1, 3).min(0), [8, 0, 5])
    np.testing.assert_allclose(tri.reshape(-1, 3).max(0), [10, 2, 5])
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (normals[:, 2] > 0).all()


def test_left_handed_orientation_flips_winding(tmp_path):
    """orientation = leftHanded reverses the triangle winding."""
    mesh = load_usd_mesh(_stage(tmp_path, QUAD.format(extra='uniform token orientation = "leftHanded"')))
    tri = mesh.vertices.reshape(-1, 3, 3)
    assert (np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] < 0).all()


@pytest.mark.parametrize("interp,values,expected", [
    ("constant", "[(1, 0, 0)]", [[1, 0, 0]] * 6),
    ("uniform", "[(0, 1, 0)]", [[0, 1, 0]] * 6),
    ("vertex", "[(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)]",
     [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 1, 1]]),
    ("faceVarying", "[(0.1, 0, 0), (0.2, 0, 0), (0.3, 0, 0), (0.4, 0, 0)]",
     [[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0], [0.1, 0, 0], [0.3, 0, 0], [0.4, 0, 0]]),
])
def test_display_color_interpolations(tmp_path, interp, values, expected):
    """displayColor maps to triangle corners correctly for every interpolation."""
    extra = f'color3f[] primvars:displayColor = {values} (interpolation = "{interp}")'
    mesh = load_usd_mesh(_stage(tmp_path, QUAD.format(extra=extra)))
    np.testing.assert_allclose(mesh.corner_colors, expected, atol=1e-6)


def test_indexed_display_color_is_flattened(tmp_path):
    """An indexed vertex primvar is expanded through its indices."""
    extra = ('color3f[] primvars:displayColor = [(1, 0, 0), (0, 0, 1)] (interpolation = "vertex")\n'
             '    int[] primvars:displayColor:indices = [1, 1, 0, 0]')
    mesh = load_usd_mesh(_stage(tmp_path, QUAD.format(extra=extra)))
    np.testing.assert_allclose(mesh.corner_colors[:3], [[0, 0, 1], [0, 0, 1], [1, 0, 0]])


MATERIAL = """
def Material "Red" {
    token outputs:surface.connect = </Red/Surface.outputs:surface>
    def Shader "Surface" {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor = (0.9, 0.1, 0.2)
        token outputs:surface
    }
}
def Material "Plain" {
    token outputs:surface.connect = </Plain/Surface.outputs:surface>
    def Shader "Surface" {
        uniform token info:id = "UsdPreviewSurface"
        token outputs:surface
    }
}
"""


def test_preview_surface_fallback_and_subsets(tmp_path):
    """Without displayColor the bound material's diffuseColor is used (its 0.18 default when unset);
    GeomSubset bindings override per face."""
    extra = "rel material:binding = </Red>"
    mesh = load_usd_mesh(_stage(tmp_path, MATERIAL + QUAD.format(extra=extra)))
    np.testing.assert_allclose(mesh.corner_colors, [[0.9, 0.1, 0.2]] * 6, atol=1e-6)
    body = MATERIAL + """
def Mesh "Two" (prepend apiSchemas = ["MaterialBindingAPI"])
{
    int[] faceVertexCounts = [3, 3]
    int[] faceVertexIndices = [0, 1, 2, 0, 2, 3]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    rel material:binding = </Red>
    uniform token subsetFamily:materialBind:familyType = "nonOverlapping"
    def GeomSubset "Second" (prepend apiSchemas = ["MaterialBindingAPI"]) {
        uniform token elementType = "face"
        uniform token familyName = "materialBind"
        int[] indices = [1]
        rel material:binding = </Plain>
    }
}"""
    mesh = load_usd_mesh(_stage(tmp_path, body, name="t.usda"))
    np.testing.assert_allclose(mesh.face_colors, [[0.9, 0.1, 0.2], [0.18, 0.18, 0.18]], atol=1e-6)


def test_units_and_up_axis_conversion(tmp_path):
    """A Y-up centimetre stage becomes Z-up metres: (x, y, z) cm -> (x, -z, y) / 100 m."""
    body = """
def Mesh "Tri" {
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(100, 0, 0), (0, 200, 0), (0, 0, 300)]
}"""
    mesh = load_usd_mesh(_stage(tmp_path, body, up="Y", mpu=0.01))
    np.testing.assert_allclose(mesh.vertices, [[1, 0, 0], [0, 0, 2], [0, -3, 0]], atol=1e-6)


def test_invisible_guide_and_inactive_prims_are_skipped(tmp_path):
    """Only the visible, default-purpose, active mesh is read; its texture kind is kept."""
    def mesh(name, meta="", extra=""):
        return QUAD.format(extra=extra).replace('"Quad" (', f'"{name}" ({meta}')
    body = (mesh("Shown", extra="custom int focusgs:textureKind = 2")
            + mesh("Hidden", extra='token visibility = "invisible"')
            + mesh("Guide", extra='uniform token purpose = "guide"')
            + mesh("Off", meta="active = false\n"))
    scene = load_usd_mesh(_stage(tmp_path, body))
    assert scene.prim_names == ["/Shown"]
    assert scene.triangle_count == 2 and (scene.texture_kinds == 2).all()


def test_errors_name_the_file_or_prim(tmp_path):
    """Missing and corrupt files, bad colour counts and empty stages give errors naming the culprit."""
    with pytest.raises(FileNotFoundError, match="missing.usda"):
        load_usd_mesh(tmp_path / "missing.usda")
    bad = tmp_path / "corrupt.usda"
    bad.write_text("#usda 1.0\ndef Mesh \"X\" { int[] faceVertexCounts = [3 ")
    with pytest.raises(ValueError, match="corrupt.usda"):
        load_usd_mesh(bad)
    extra = 'color3f[] primvars:displayColor = [(1, 0, 0)] (interpolation = "vertex")'
    with pytest.raises(ValueError, match="/Quad.*vertex"):
        load_usd_mesh(_stage(tmp_path, QUAD.format(extra=extra), name="few.usda"))
    with pytest.raises(ValueError, match="empty.usda.*no visible mesh"):
        load_usd_mesh(_stage(tmp_path, 'def Xform "Nothing" {}', name="empty.usda"))
