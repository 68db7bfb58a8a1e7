"""Tests for the Warp ground-truth ray caster (kernels/raycast.py via focusgs_warp.data.render_gt)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from focusgs_warp.data.render_gt import AMBIENT, render_views, subpixel_offsets
from focusgs_warp.data.usd_mesh import MeshScene


def _scene(tri_vertices, colors, kinds=None) -> MeshScene:
    v = np.asarray(tri_vertices, dtype=np.float32).reshape(-1, 3)
    t = len(v) // 3
    c = np.asarray(colors, dtype=np.float32).reshape(-1, 3)
    return MeshScene(vertices=v, triangles=np.arange(3 * t, dtype=np.int32).reshape(t, 3),
                     corner_colors=np.broadcast_to(c, v.shape).copy() if len(c) == 1 else c,
                     texture_kinds=np.zeros(t, np.int32) if kinds is None else np.asarray(kinds, np.int32),
                     prim_paths=np.zeros(t, np.int32), prim_names=["/Test"])


def _ground(size=500.0, color=(0.6, 0.4, 0.2)) -> MeshScene:
    s = size
    return _scene([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, -s, 0], [s, s, 0], [-s, s, 0]], [color])


def _camera(height=2.0, pitch_deg=10.0):
    """A camera at (0, 0, height) looking along +y, pitched down; returns (K, viewmat, c2w)."""
    p = np.radians(pitch_deg)
    fwd = np.array([0.0, np.cos(p), -np.sin(p)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, fwd], axis=1)
    c2w[:3, 3] = [0.0, 0.0, height]
    K = np.array([[60.0, 0, 40.3], [0, 55.0, 29.7], [0, 0, 1]])
    return K, np.linalg.inv(c2w), c2w


def test_depth_matches_analytic_plane(device):
    """Camera-z depth of a ground plane equals -h / (R r)_z for every below-horizon pixel; sky is 0."""
    K, vm, c2w = _camera()
    out = render_views(_ground(), K[None], vm[None], 80, 60, spp=1, device=device)
    assert out.depth.device.type == device.type
    v, u = np.mgrid[0:60, 0:80] + 0.5
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    with np.errstate(divide="ignore"):
        expected = np.where(rays[..., 2] < -1e-3, -2.0 / rays[..., 2], 0.0)
    depth = out.depth[0].cpu().numpy()
    near = (expected > 0) & (expected < 200)
    assert near.sum() > 1000 and (expected == 0).sum() > 100
    np.testing.assert_allclose(depth[near], expected[near], rtol=2e-4)
    assert (depth[expected == 0] == 0).all()


def test_flat_plane_colour_is_albedo_times_lambert(device):
    """A flat-textured horizontal plane shows albedo * (ambient + (1 - ambient) max(n.sun, 0))."""
    K, vm, _ = _camera(pitch_deg=60.0)
    sun = np.array([0.3, -0.2, 0.9])
    out = render_views(_ground(color=(0.5, 0.4, 0.3)), K[None], vm[None], 80, 60, spp=4, device=device, sun=sun)
    light = AMBIENT * 1.0 + (1 - AMBIENT) * (sun / np.linalg.norm(sun))[2]
    rgb = out.rgb[0].cpu().numpy()
    np.testing.assert_allclose(rgb[30:, :], np.broadcast_to(np.array([0.5, 0.4, 0.3]) * light, rgb[30:].shape),
                               atol=1e-5)


def test_barycentric_colour_interpolation(device):
    """Corner colours are interpolated with the hit's barycentrics (checked at the pixel centres)."""
    tri = np.array([[-3.0, 5.0, -3.0], [3.0, 5.0, -3.0], [0.0, 5.0, 3.0]])
    colors = np.eye(3)
    K = np.array([[20.0, 0, 20], [0, 20.0, 20], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=float)  # cam x=+x, y=-z, z=+y
    # ambient 1 and a sun in the plane make light = 1 * (0.75 + 0.25 n_z) = 0.75 for this vertical triangle
    out = render_views(_scene(tri, colors), K[None], np.linalg.inv(c2w)[None], 40, 40, spp=1, device=device,
                       ambient=1.0, sun=(0, 0, 1))
    v, u = np.mgrid[0:40, 0:40] + 0.5
    px, pz = (u - 20) / 20 * 5, -(v - 20) / 20 * 5  # world x, z on the plane y = 5
    a = np.array([[tri[0, 0] - tri[2, 0], tri[1, 0] - tri[2, 0]], [tri[0, 2] - tri[2, 2], tri[1, 2] - tri[2, 2]]])
    w = np.linalg.solve(a, np.stack([px - tri[2, 0], pz - tri[2, 2]], -1)[..., None])[..., 0]
    bary = np.concatenate([w, 1 - w.sum(-1, keepdims=True)], -1)
    inside = (bary > 0.02).all(-1)
    rgb = out.rgb[0].cpu().numpy()
    np.testing.assert_allclose(rgb[inside], 0.75 * bary[inside], atol=2e-3)
    assert (out.depth[0].cpu().numpy()[inside] == pytest.approx(5.0, rel=1e-5))


def test_antialiasing_blends_edges(device):
    """With one sample per pixel an edge is binary; with several the edge pixels take mixed values."""
    tri = [[-0.95, 5, -10], [0.95, 5, -10], [0.95, 5, 10]]  # a slanted edge in front of the sky
    K = np.array([[20.0, 0, 10], [0, 20.0, 10], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=float)
    vm = np.linalg.inv(c2w)[None]
    scene = _scene(tri, [(0.0, 0.0, 0.0)])
    one = render_views(scene, K[None], vm, 20, 20, spp=1, device=device).rgb[0, ..., 2].cpu().numpy()
    many = render_views(scene, K[None], vm, 20, 20, spp=16, device=device).rgb[0, ..., 2].cpu().numpy()
    assert len(np.unique(np.round(one[one < 0.05], 4))) == 1  # the black triangle, exactly black
    mixed = (many > 0.05) & (many < 0.7)
    assert mixed.sum() >= 10
    assert ((one[mixed] < 0.01) | (one[mixed] > 0.7)).all()


def test_textures_modulate_and_are_deterministic(device):
    """A noise-textured plane varies across pixels, identically on every render."""
    scene = _ground()
    scene.texture_kinds[:] = 2
    K, vm, _ = _camera(pitch_deg=45.0)
    a = render_views(scene, K[None], vm[None], 80, 60, spp=1, device=device).rgb
    b = render_views(scene, K[None], vm[None], 80, 60, spp=1, device=device).rgb
    assert torch.equal(a, b)
    assert a[0, 40:, :, 0].std() > 0.01


def test_subpixel_offsets():
    """Offsets stay inside the pixel, are distinct, and spp=1 is the centre."""
    np.testing.assert_array_equal(subpixel_offsets(1), [[0.5, 0.5]])
    for spp in (4, 7):
        off = subpixel_offsets(spp)
        assert off.shape == (spp, 2) and (off >= 0).all() and (off < 1).all()
        assert len(np.unique(off, axis=0)) == spp


def test_bad_inputs_name_the_argument():
    """Wrong shapes, counts and settings raise errors that name the argument."""
    K, vm, _ = _camera()
    scene = _ground()
    with pytest.raises(ValueError, match="Ks"):
        render_views(scene, K, vm[None], 8, 8)
    with pytest.raises(ValueError, match="Ks and viewmats"):
        render_views(scene, np.stack([K, K]), vm[None], 8, 8)
    with pytest.raises(ValueError, match="spp"):
        render_views(scene, K[None], vm[None], 8, 8, spp=0)
    with pytest.raises(ValueError, match="viewmats"):
        render_views(scene, K[None], np.full((1, 4, 4), np.nan), 8, 8)
    with pytest.raises(ValueError, match="sun"):
        render_views(scene, K[None], vm[None], 8, 8, sun=(0, 0, 0))
