"""Tests for focusgs_warp.geometry (rays, projection, look-at)."""

import torch

from focusgs_warp.geometry import camera_centers, look_at_viewmat, pixel_rays, plucker_rays, project_points


def _cams():
    Ks = torch.tensor([[[50.0, 0, 16.3], [0, 45.0, 12.1], [0, 0, 1]]]).repeat(2, 1, 1)
    vm = torch.stack([look_at_viewmat((0, 0, 0), (0, 1, 0)), look_at_viewmat((3, -2, 1.5), (0, 5, 0.5))])
    return Ks, vm


def test_rays_reproject_to_their_pixel_centres():
    """o + d r projects back to the pixel centre it came from, with camera z = d."""
    Ks, vm = _cams()
    o, r = pixel_rays(Ks, vm, 24, 32)
    pts = o + 7.5 * r
    uv, z, valid = project_points(pts.reshape(2, -1, 3)[0], Ks[:1], vm[:1])
    v, u = torch.meshgrid(torch.arange(24) + 0.5, torch.arange(32) + 0.5, indexing="ij")
    assert valid.all()
    torch.testing.assert_close(z[0], torch.full((24 * 32,), 7.5), atol=1e-4, rtol=0)
    torch.testing.assert_close(uv[0], torch.stack([u, v], -1).reshape(-1, 2), atol=1e-3, rtol=0)


def test_look_at_and_centres():
    """The look-at camera sits at eye, looks along +z at target, and is a rotation."""
    m = look_at_viewmat((1.0, 2.0, 3.0), (1.0, 10.0, 3.0))
    torch.testing.assert_close(camera_centers(m[None])[0], torch.tensor([1.0, 2.0, 3.0]))
    R = m[:3, :3]
    torch.testing.assert_close(R @ R.T, torch.eye(3), atol=1e-6, rtol=0)
    assert torch.det(R) > 0
    cam = m @ torch.tensor([1.0, 10.0, 3.0, 1.0])
    torch.testing.assert_close(cam[:3], torch.tensor([0.0, 0.0, 8.0]), atol=1e-5, rtol=0)
    # world z-up maps to camera -y (image up)
    assert (R @ torch.tensor([0.0, 0.0, 1.0]))[1] < -0.99


def test_plucker_moment_is_origin_independent_along_ray():
    """The Plücker moment o x d is the same for any origin on the ray."""
    o = torch.tensor([[1.0, 2.0, 3.0]])
    d = torch.tensor([[0.0, 2.0, 1.0]])
    a = plucker_rays(o, d)
    b = plucker_rays(o + 3.0 * d, d)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_geometry_ignores_bf16_autocast():
    """Under bf16 autocast the projection, rays and key points keep full precision (their einsums would otherwise
    run as bf16 matmuls: decimetres at 50 m, up to 1.8 px at 400 px) and take bf16 points up to the cameras' dtype."""
    from focusgs_warp.model.deformable_attention import gaussian_key_points

    g = torch.Generator().manual_seed(0)
    Ks = torch.tensor([[320.0, 0.0, 200.0], [0.0, 320.0, 112.0], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    viewmats = torch.stack([look_at_viewmat((0.0, 0.0, 1.5), (40.0, 3.0, 1.0)),
                            look_at_viewmat((1.0, -2.0, 1.6), (-30.0, 20.0, 2.0))])
    points = torch.rand(50, 4, 3, generator=g) * torch.tensor([80.0, 60.0, 5.0]) - torch.tensor([40.0, 30.0, 0.0])
    quats = torch.randn(50, 4, generator=g)
    scales, local = torch.rand(50, 3, generator=g) + 0.1, torch.randn(50, 5, 3, generator=g)
    plain = (project_points(points, Ks, viewmats), pixel_rays(Ks, viewmats, 8, 12),
             gaussian_key_points(points[:, 0], scales, quats, local))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        cast = (project_points(points, Ks, viewmats), pixel_rays(Ks, viewmats, 8, 12),
                gaussian_key_points(points[:, 0], scales, quats, local.bfloat16()))
        from_bf16 = project_points(points.bfloat16(), Ks, viewmats)[0]
    for a, b in zip(torch.utils._pytree.tree_leaves(plain), torch.utils._pytree.tree_leaves(cast)):
        assert a.dtype == b.dtype
        if a.is_floating_point() and b is not cast[2]:
            torch.testing.assert_close(b, a, rtol=0, atol=0)
    torch.testing.assert_close(cast[2], gaussian_key_points(points[:, 0], scales, quats, local.bfloat16().float()))
    assert from_bf16.dtype == torch.float32
