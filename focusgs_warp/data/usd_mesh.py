"""Read every visible mesh of a USD stage as world-space triangles with colours (for ray casting).

Handles: traversal through instances (inactive / abstract prims skipped), ``invisible`` prims and the
``guide`` / ``proxy`` purposes skipped, world transforms from ``UsdGeom.XformCache`` at one time code,
the stage's ``metersPerUnit`` / ``upAxis`` converted to our Z-up metres (docs/conventions.md), fan
triangulation of n-gons ``(s, s+k, s+k+1)`` (convex faces), ``holeIndices`` dropped, winding reversed for
``leftHanded`` meshes and mirroring transforms, ``displayColor`` with any interpolation (constant, uniform,
vertex / varying, faceVarying; indexed primvars flattened), and when it is missing the bound
``UsdPreviewSurface`` ``diffuseColor`` (per GeomSubset where material subsets exist). Subdivision is
ignored: the control cage is used. Implicit prims (Cube, Sphere, ...) are not meshed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from focusgs_warp.io.usd_open import open_stage

DEFAULT_COLOR = (0.5, 0.5, 0.5)  # meshes with neither displayColor nor a material
PREVIEW_SURFACE_DIFFUSE = (0.18, 0.18, 0.18)  # UsdPreviewSurface's own diffuseColor fallback


@dataclass
class MeshScene:
    """A triangle soup in world space (Z-up, metres).

    Attributes:
        vertices: corner positions, float32 [T*3, 3], m (corner ``3t + c`` of triangle ``t``).
        triangles: vertex indices, int32 [T, 3] (``arange(3T).reshape(T, 3)``: corners are not shared).
        corner_colors: linear RGB per corner, float32 [T*3, 3] (per-face colours repeated 3 times).
        texture_kinds: ``focusgs:textureKind`` per triangle (0 = flat), int32 [T].
        prim_paths: the source mesh prim of each triangle as an index into ``prim_names``, int32 [T].
        prim_names: the mesh prim paths, one per source mesh.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    corner_colors: np.ndarray
    texture_kinds: np.ndarray
    prim_paths: np.ndarray
    prim_names: list[str]

    @property
    def triangle_count(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def face_colors(self) -> np.ndarray:
        """Mean corner colour per triangle, float32 [T, 3]."""
        return self.corner_colors.reshape(-1, 3, 3).mean(axis=1)


def fan_triangulate(counts: np.ndarray, indices: np.ndarray, *, holes=()) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate faces.

    Args:
        counts: vertices per face, int [F].
        indices: face-vertex indices, int [sum(counts)].
        holes: face indices to drop.

    Returns:
        corners: face-corner positions (indices into ``indices``), int64 [T, 3];
        faces: the face of each triangle, int64 [T].
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.sum() != len(indices):
        raise ValueError(f"faceVertexIndices: expected {int(counts.sum())} entries (sum of faceVertexCounts), "
                         f"got {len(indices)}")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    keep = counts >= 3
    if len(holes):
        keep[np.asarray(holes, dtype=np.int64)] = False
    ntri = np.where(keep, counts - 2, 0)
    faces = np.repeat(np.arange(len(counts)), ntri)
    first = np.concatenate([[0], np.cumsum(ntri)[:-1]])
    k = np.arange(len(faces)) - np.repeat(first, ntri) + 1
    s = starts[faces]
    return np.stack([s, s + k, s + k + 1], axis=1), faces


def _open(path):
    from pxr import Usd

    if isinstance(path, Usd.Stage):
        return path

    return open_stage(path, what="USD stage")


def _stage_transform(stage) -> np.ndarray:
    """4x4 column-vector matrix from stage units / up axis to Z-up metres."""
    from pxr import UsdGeom

    out = np.eye(4) * UsdGeom.GetStageMetersPerUnit(stage)
    out[3, 3] = 1.0
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y:  # (x, y, z)_Yup -> (x, -z, y)_Zup
        out = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64) @ out
    return out


def _material_color(material) -> tuple[float, float, float] | None:
    from pxr import UsdShade

    if not material:
        return None
    shader = material.ComputeSurfaceSource()[0]
    if not shader:
        return None
    if shader.GetIdAttr().Get() != "UsdPreviewSurface":
        return None
    inp = shader.GetInput("diffuseColor")
    value = inp.Get() if inp else None
    if value is None and inp and inp.HasConnectedSource():
        src = UsdShade.ConnectableAPI(inp.GetConnectedSources()[0][0].source.GetPrim())
        fallback = src.GetInput("fallback") if src else None
        value = fallback.Get() if fallback else None
        value = None if value is None else tuple(value)[:3]
    return tuple(float(c) for c in (value if value is not None else PREVIEW_SURFACE_DIFFUSE))[:3]


def _corner_colors(mesh, prim, time, corners, faces, counts, npoints) -> np.ndarray:
    """Colour per triangle corner, [T, 3, 3], from displayColor or the bound material."""
    from pxr import UsdGeom, UsdShade

    where = prim.GetPath().pathString
    pv = mesh.GetDisplayColorPrimvar()
    values = pv.ComputeFlattened(time) if pv and pv.HasAuthoredValue() else None
    if values is not None and len(values):
        colors = np.asarray(values, dtype=np.float32).reshape(-1, 3)
        interp = pv.GetInterpolation()
        sizes = {UsdGeom.Tokens.constant: 1, UsdGeom.Tokens.uniform: len(counts),
                 UsdGeom.Tokens.vertex: npoints, UsdGeom.Tokens.varying: npoints,
                 UsdGeom.Tokens.faceVarying: int(np.sum(counts))}
        if interp not in sizes:
            raise ValueError(f"{where}: displayColor interpolation {interp!r} is not supported")
        if len(colors) < sizes[interp]:
            raise ValueError(f"{where}: displayColor with {interp} interpolation needs {sizes[interp]} "
                             f"values, got {len(colors)}")
        if interp == UsdGeom.Tokens.constant:
            return np.broadcast_to(colors[0], corners.shape + (3,)).copy()
        if interp == UsdGeom.Tokens.uniform:
            return np.repeat(colors[faces][:, None, :], 3, axis=1)
        if interp == UsdGeom.Tokens.faceVarying:
            return colors[corners]
        fvi = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time), dtype=np.int64)
        return colors[fvi[corners]]
    face_rgb = np.empty((len(counts), 3), dtype=np.float32)
    binding = UsdShade.MaterialBindingAPI(prim)
    face_rgb[:] = _material_color(binding.ComputeBoundMaterial()[0]) or DEFAULT_COLOR
    for subset in binding.GetMaterialBindSubsets():
        rgb = _material_color(UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0])
        if rgb is not None:
            face_rgb[np.asarray(subset.GetIndicesAttr().Get(time), dtype=np.int64)] = rgb
    return np.repeat(face_rgb[faces][:, None, :], 3, axis=1)


def _read_mesh(mesh, prim, time, xform_cache, stage_mat):
    """World-space corner positions [T, 3, 3], colours [T, 3, 3] and triangle count of one mesh."""
    from pxr import UsdGeom

    where = prim.GetPath().pathString
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None or len(counts) == 0:
        return None
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts, indices = np.asarray(counts, dtype=np.int64), np.asarray(indices, dtype=np.int64)
    ok, reason = UsdGeom.Mesh.ValidateTopology(indices.tolist(), counts.tolist(), len(points))
    if not ok:
        raise ValueError(f"{where}: invalid mesh topology ({reason})")
    holes = mesh.GetHoleIndicesAttr().Get(time)
    corners, faces = fan_triangulate(counts, indices, holes=() if holes is None else np.asarray(holes))
    if len(faces) == 0:
        return None
    m_row = np.asarray(xform_cache.GetLocalToWorldTransform(prim), dtype=np.float64)  # world = [p,1] @ M
    m = stage_mat @ m_row.T
    world = points @ m[:3, :3].T + m[:3, 3]
    colors = _corner_colors(mesh, prim, time, corners, faces, counts, len(points))
    flip = (mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded) != (np.linalg.det(m[:3, :3]) < 0)
    if flip:
        corners, colors = corners[:, [0, 2, 1]], colors[:, [0, 2, 1]]
    return world[indices[corners]], colors


def load_usd_mesh(path, *, time: float = 0.0) -> MeshScene:
    """All visible meshes of a USD stage (file path or ``Usd.Stage``) at time code ``time``.

    Raises:
        FileNotFoundError: the file does not exist. ValueError: it cannot be opened, or a mesh is invalid
        (the message names the prim), or the stage holds no triangles.
    """
    from pxr import Usd, UsdGeom

    stage = _open(path)
    name = stage.GetRootLayer().identifier
    t = Usd.TimeCode(float(time))
    cache = UsdGeom.XformCache(t)
    stage_mat = _stage_transform(stage)
    pos, col, kinds, owners, names = [], [], [], [], []
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        img = UsdGeom.Imageable(prim)
        if img.ComputeVisibility(t) == UsdGeom.Tokens.invisible:
            continue
        if img.ComputePurpose() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
            continue
        out = _read_mesh(UsdGeom.Mesh(prim), prim, t, cache, stage_mat)
        if out is None:
            continue
        attr = prim.GetAttribute("focusgs:textureKind")
        kind = attr.Get() if attr and attr.HasValue() else 0
        pos.append(out[0])
        col.append(out[1])
        kinds.append(np.full(len(out[0]), int(kind), dtype=np.int32))
        owners.append(np.full(len(out[0]), len(names), dtype=np.int32))
        names.append(prim.GetPath().pathString)
    if not pos:
        raise ValueError(f"{name!r}: the stage has no visible mesh triangles")
    vertices = np.concatenate(pos).reshape(-1, 3).astype(np.float32)
    tri_count = len(vertices) // 3
    return MeshScene(
        vertices=vertices,
        triangles=np.arange(3 * tri_count, dtype=np.int32).reshape(tri_count, 3),
        corner_colors=np.concatenate(col).reshape(-1, 3).astype(np.float32),
        texture_kinds=np.concatenate(kinds),
        prim_paths=np.concatenate(owners),
        prim_names=names,
    )


__all__ = ["MeshScene", "fan_triangulate", "load_usd_mesh"]
