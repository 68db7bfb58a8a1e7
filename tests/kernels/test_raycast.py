"""raycast_render through its launcher: one triangle facing the camera, against numpy ray-plane geometry."""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from focusgs_warp.kernels import raycast as kr
from focusgs_warp.runtime import wp_view

W, H = 12, 10


def _render(wdev, device, *, spp_offsets):
    # triangle in the plane z = 5 (camera at the origin looking down +z), covering part of the image
    points = wp.array(np.array([[-2, -2, 5], [3, -2, 5], [-2, 3, 5]], dtype=np.float32), dtype=wp.vec3, device=wdev)
    mesh = wp.Mesh(points=points, indices=wp.array(np.arange(3, dtype=np.int32), dtype=wp.int32, device=wdev))
    colors = wp.array(np.full((3, 3), 0.5, dtype=np.float32), dtype=wp.vec3, device=wdev)
    kinds = wp.array(np.zeros(1, dtype=np.int32), dtype=wp.int32, device=wdev)
    scene = kr.raycast_scene(mesh, colors, kinds, sun=(0.0, 0.0, -1.0), ambient=0.25, max_t=100.0)
    K = np.array([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1]], dtype=np.float32)
    cams = kr.raycast_cameras(wp.array(K[None], dtype=wp.mat33, device=wdev),
                              wp.array(np.eye(3, dtype=np.float32)[None], dtype=wp.mat33, device=wdev),
                              wp.array(np.zeros((1, 3), dtype=np.float32), dtype=wp.vec3, device=wdev))
    rgb = torch.empty(1, H, W, 3, device=device)
    depth = torch.empty(1, H, W, device=device)
    offsets = wp.array(np.asarray(spp_offsets, dtype=np.float32), dtype=wp.vec2, device=wdev)
    kr.raycast_render_launch(scene, cams, offsets, wp_view(rgb, wp.vec3), wp_view(depth))
    return rgb[0].cpu().numpy(), depth[0].cpu().numpy(), K


def test_depth_is_camera_z_of_the_plane_and_zero_on_misses(device, wdev):
    rgb, depth, K = _render(wdev, device, spp_offsets=[[0.5, 0.5]])
    v, u = np.mgrid[0:H, 0:W] + 0.5
    x, y = 5 * (u - K[0, 2]) / K[0, 0], 5 * (v - K[1, 2]) / K[1, 1]  # hit point on z = 5
    inside = (x > -2) & (y > -2) & (x + y < 1)
    edge = np.abs(x + y - 1) < 0.6  # pixels whose centre ray grazes the hypotenuse
    assert inside.sum() > 20 and (~inside).sum() > 20
    np.testing.assert_allclose(depth[inside & ~edge], 5.0, rtol=1e-5)
    assert (depth[~inside & ~edge] == 0).all()
    # the lit face points at the camera (normal -z, sun along -z): albedo * (ambient * 0.5 + 1 - ambient)
    np.testing.assert_allclose(rgb[inside & ~edge], 0.5 * (0.25 * 0.5 + 0.75), rtol=1e-5)


def test_rgb_averages_the_subpixel_samples(device, wdev):
    """Two samples per pixel: the average of the two single-sample renders."""
    a = _render(wdev, device, spp_offsets=[[0.1, 0.2]])[0]
    b = _render(wdev, device, spp_offsets=[[0.8, 0.7]])[0]
    both = _render(wdev, device, spp_offsets=[[0.1, 0.2], [0.8, 0.7]])[0]
    np.testing.assert_allclose(both, (a + b) / 2, rtol=1e-6, atol=1e-7)
    assert not np.allclose(a, b)
