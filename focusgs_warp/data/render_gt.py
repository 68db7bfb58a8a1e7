"""Ground-truth RGB and camera-z depth of a :class:`~focusgs_warp.data.usd_mesh.MeshScene` (Warp ray casting).

Conventions: docs/conventions.md (OpenCV cameras, world-to-camera ``viewmats``, ``Ks`` in pixels, pixel
centres at +0.5, depth = camera z in metres, 0 where the ray hits nothing). The shading model is described
in ``kernels/raycast.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from focusgs_warp.checks import check_finite_float, check_positive_int

SUN_DIRECTION = (0.35, -0.45, 0.82)  # towards the sun, scene frame (normalised inside)
AMBIENT = 0.35
MAX_RAY_T = 2000.0  # in units of the ray direction's length (>= 1), so at least 2 km


@dataclass
class PreparedMesh:
    """A MeshScene uploaded to one Warp device with its BVH built (reuse it across many views)."""

    mesh: object  # wp.Mesh
    corner_colors: object  # wp.array(vec3) [T*3]
    texture_kinds: object  # wp.array(int32) [T]
    device: str  # Warp device string


@dataclass
class RenderedViews:
    """Rendered views: ``rgb`` float32 [V, H, W, 3] in [0, 1]; ``depth`` float32 [V, H, W] (m, 0 = sky)."""

    rgb: torch.Tensor
    depth: torch.Tensor


def prepare_mesh(scene, *, device="cpu", points=None) -> PreparedMesh:
    """Upload ``scene`` (a MeshScene) to ``device`` (torch device or string) and build its BVH.

    ``points``: optional float32 torch tensor ``[P, 3]`` on ``device`` to use as the mesh's vertices (shared
    storage, so moving them and calling ``mesh.refit()`` animates the mesh); default: ``scene.vertices``.
    """
    import warp as wp

    from focusgs_warp.runtime import init, warp_device, wp_view

    init()
    wdev = warp_device(device)
    if points is None:
        points = wp.array(np.ascontiguousarray(scene.vertices, dtype=np.float32), dtype=wp.vec3, device=wdev)
    else:
        points = wp_view(points, wp.vec3)
    indices = wp.array(np.ascontiguousarray(scene.triangles.reshape(-1), dtype=np.int32), dtype=wp.int32,
                       device=wdev)
    return PreparedMesh(
        mesh=wp.Mesh(points=points, indices=indices),
        corner_colors=wp.array(np.ascontiguousarray(scene.corner_colors, dtype=np.float32), dtype=wp.vec3,
                               device=wdev),
        texture_kinds=wp.array(np.ascontiguousarray(scene.texture_kinds, dtype=np.int32), dtype=wp.int32,
                               device=wdev),
        device=wdev,
    )


def subpixel_offsets(spp: int) -> np.ndarray:
    """``spp`` sample positions inside a pixel, float32 [spp, 2] in [0, 1): the centre for 1, a rotated
    grid for 4, else the R2 low-discrepancy sequence (all deterministic)."""
    check_positive_int("spp", spp)
    if spp == 1:
        return np.array([[0.5, 0.5]], dtype=np.float32)
    if spp == 4:
        return np.array([[0.375, 0.125], [0.875, 0.375], [0.125, 0.625], [0.625, 0.875]], dtype=np.float32)
    g = 1.32471795724474602596
    n = np.arange(spp, dtype=np.float64)[:, None]
    return np.mod(0.5 + n * np.array([1 / g, 1 / g**2]), 1.0).astype(np.float32)


def _as_numpy(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().double().numpy()
    value = np.asarray(value, dtype=np.float64)
    if value.ndim != len(shape) or value.shape[1:] != shape[1:]:
        raise ValueError(f"{name}: expected shape [V, {', '.join(map(str, shape[1:]))}], got {list(value.shape)}")
    if not np.isfinite(value).all():
        raise ValueError(f"{name}: contains NaN or inf values")
    return value


def render_views(mesh_scene, Ks, viewmats, width: int, height: int, *, spp: int = 4, device="cpu",
                 sun=SUN_DIRECTION, ambient: float = AMBIENT) -> RenderedViews:
    """Ray-cast ``V`` views of a mesh.

    Args:
        mesh_scene: a MeshScene, or a PreparedMesh (then ``device`` is ignored: its device is used).
        Ks: intrinsics in pixels [V, 3, 3] (torch or numpy).
        viewmats: world-to-camera (OpenCV) in the mesh's frame [V, 4, 4].
        width, height: image size in pixels.
        spp: RGB samples per pixel (antialiasing); depth always uses the pixel centre.
        device: torch device (or string) to render on.
        sun: direction towards the sun in the mesh frame [3]; ambient: ambient light fraction in [0, 1].

    Returns:
        RenderedViews with torch tensors on the render device.
    """
    import warp as wp

    from focusgs_warp.runtime import init, stream_scope, wp_view

    check_positive_int("width", width)
    check_positive_int("height", height)
    check_positive_int("spp", spp)
    check_finite_float("ambient", ambient, minimum=0.0)
    if ambient > 1.0:
        raise ValueError(f"ambient: expected a number in [0, 1], got {ambient}")
    Ks = _as_numpy("Ks", Ks, (0, 3, 3))
    viewmats = _as_numpy("viewmats", viewmats, (0, 4, 4))
    if len(Ks) != len(viewmats):
        raise ValueError(f"Ks and viewmats: expected the same V, got {len(Ks)} and {len(viewmats)}")
    sun = np.asarray(sun, dtype=np.float64).reshape(-1)
    if sun.shape != (3,) or not np.isfinite(sun).all() or np.linalg.norm(sun) == 0:
        raise ValueError(f"sun: expected a finite non-zero 3-vector, got {sun.tolist()}")
    init()
    prepared = mesh_scene if isinstance(mesh_scene, PreparedMesh) else prepare_mesh(mesh_scene, device=device)
    wdev = prepared.device
    c2w = np.linalg.inv(viewmats)
    V = len(Ks)
    rgb = torch.empty((V, height, width, 3), dtype=torch.float32, device=wdev)  # every pixel is written
    depth = torch.empty((V, height, width), dtype=torch.float32, device=wdev)
    if V == 0:
        return RenderedViews(rgb=rgb, depth=depth)
    from focusgs_warp.kernels import raycast

    with stream_scope(wdev):  # on CUDA: torch's current stream, ordered with the torch allocations
        scene = raycast.raycast_scene(prepared.mesh, prepared.corner_colors, prepared.texture_kinds,
                                      sun=(sun / np.linalg.norm(sun)).tolist(), ambient=ambient, max_t=MAX_RAY_T)
        cams = raycast.raycast_cameras(
            wp.array(Ks.astype(np.float32), dtype=wp.mat33, device=wdev),
            wp.array(np.ascontiguousarray(c2w[:, :3, :3]).astype(np.float32), dtype=wp.mat33, device=wdev),
            wp.array(np.ascontiguousarray(c2w[:, :3, 3]).astype(np.float32), dtype=wp.vec3, device=wdev))
        raycast.raycast_render_launch(scene, cams, wp.array(subpixel_offsets(spp), dtype=wp.vec2, device=wdev),
                                      wp_view(rgb, wp.vec3), wp_view(depth))
    return RenderedViews(rgb=rgb, depth=depth)

__all__ = ["AMBIENT", "PreparedMesh", "RenderedViews", "SUN_DIRECTION", "prepare_mesh", "render_views",
           "subpixel_offsets"]
