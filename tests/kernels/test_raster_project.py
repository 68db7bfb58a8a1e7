"""raster_project_fwd / _bwd through their launchers against the torch twin (focusgs_warp.reference.rasterize)."""

from __future__ import annotations

import pytest
import torch
import warp as wp

from focusgs_warp.kernels import raster_project as kp
from focusgs_warp.kernels.generic import mat, vec
from focusgs_warp.reference.rasterize import gaussian_extent_sigmas, project
from focusgs_warp.runtime import wp_float, wp_view

W, H = 40, 30


def _scene(dtype, device):
    g = torch.Generator().manual_seed(3)
    n = 9
    means = torch.cat([torch.rand(n - 1, 3, generator=g) * 2 - 1, torch.tensor([[0.0, 0.0, -9.0]])])  # last: behind
    means[:-1, 2] += 4.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.3 + 0.05
    opac = torch.rand(n, generator=g) * 0.8 + 0.1
    K = torch.tensor([[30.0, 0, W / 2], [0, 32.0, H / 2], [0, 0, 1]])
    vm = torch.eye(4).repeat(2, 1, 1)
    vm[1, :3, 3] = torch.tensor([0.3, -0.2, 0.5])
    vm[1, :3, :3] = torch.linalg.matrix_exp(torch.tensor([[0, -0.2, 0.1], [0.2, 0, -0.1], [-0.1, 0.1, 0]]))
    return [t.to(dtype=dtype, device=device) for t in (means, quats, scales, opac, vm, K[None].repeat(2, 1, 1))]


def _packs(means, quats, scales, opac, vm, Ks):
    s = wp_float(means.dtype)
    cam = kp.raster_camera(wp_view(vm, mat(4, 4, s)), wp_view(Ks, mat(3, 3, s)), width=W, height=H, near=0.01,
                           far=1e10, eps2d=0.3)
    gaussians = kp.raster_gaussians(wp_view(means, vec(3, s)), wp_view(quats, vec(4, s)), wp_view(scales, vec(3, s)),
                                    wp_view(opac))
    return cam, gaussians


def _splat_tensors(pairs, dtype, device):
    return [torch.zeros(pairs, c, dtype=dtype, device=device) for c in (2, 3)] + [
        torch.zeros(pairs, dtype=dtype, device=device)]


def _splats(m2, cn, d):
    s = wp_float(d.dtype)
    return kp.raster_splats(wp_view(m2, vec(2, s)), wp_view(cn, vec(3, s)), wp_view(d))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fwd_matches_twin(device, wdev, dtype):
    """Means2d, conics, depths of visible pairs equal the twin; extents are k sigma; culled pairs are zero."""
    scene = _scene(dtype, device)
    means, quats, scales, opac, vm, Ks = scene
    v, n = vm.shape[0], means.shape[0]
    m2, cn, d = _splat_tensors(v * n, dtype, device)
    ext = torch.zeros(v * n, 2, dtype=dtype, device=device)
    cam, gaussians = _packs(*scene)
    kp.raster_project_fwd_launch(cam, gaussians, _splats(m2, cn, d), wp_view(ext, vec(2, wp_float(dtype))))
    r_m2, r_cn, r_d, valid = project(means, quats, scales, vm, Ks, W, H)
    valid = valid.reshape(-1)
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(d, r_d.reshape(-1), **tol)
    torch.testing.assert_close(m2[valid], r_m2.reshape(-1, 2)[valid], **tol)
    torch.testing.assert_close(cn[valid], r_cn.reshape(-1, 3)[valid], **tol)
    a, b, c = r_cn.reshape(-1, 3).unbind(-1)
    det = a * c - b * b
    k = torch.tensor([gaussian_extent_sigmas(float(o)) for o in opac], dtype=dtype, device=device).repeat(v)
    expect = torch.stack([k * (c / det).sqrt(), k * (a / det).sqrt()], -1)  # sqrt of the covariance diagonal
    torch.testing.assert_close(ext[valid], expect[valid], **tol)
    assert not valid.all() and (ext[~valid] == 0).all()


def test_fwd_culls_undefined_inputs(device, wdev):
    """A zero quaternion or a negative scale gets no extent (it is never binned)."""
    scene = _scene(torch.float32, device)
    scene[1][0] = 0.0
    scene[2][1, 0] = -0.1
    v, n = scene[4].shape[0], scene[0].shape[0]
    m2, cn, d = _splat_tensors(v * n, torch.float32, device)
    ext = torch.zeros(v * n, 2, device=device)
    kp.raster_project_fwd_launch(*_packs(*scene), _splats(m2, cn, d), wp_view(ext, wp.vec2))
    ext = ext.view(v, n, 2)
    assert (ext[:, :2] == 0).all() and (ext[:, 2:-1, 0] > 0).all()


def test_bwd_matches_twin_autograd(device, wdev):
    """The VJP for random cotangents equals torch autograd through the twin (float64)."""
    scene = _scene(torch.float64, device)
    means, quats, scales, opac, vm, Ks = scene
    v, n = vm.shape[0], means.shape[0]
    m2, cn, d = _splat_tensors(v * n, torch.float64, device)
    ext = torch.zeros(v * n, 2, dtype=torch.float64, device=device)
    cam, gaussians = _packs(*scene)
    kp.raster_project_fwd_launch(cam, gaussians, _splats(m2, cn, d), wp_view(ext, wp.vec2d))
    g = torch.Generator().manual_seed(5)
    adj = [torch.randn(t.shape, generator=g, dtype=torch.float64).to(device) for t in (m2, cn, d)]
    out = [torch.zeros_like(t) for t in (means, quats, scales)]
    kp.raster_project_bwd_launch(cam, gaussians, wp_view(ext, wp.vec2d), _splats(*adj), wp_view(out[0], wp.vec3d),
                                 wp_view(out[1], wp.vec4d), wp_view(out[2], wp.vec3d))
    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales)]
    r_m2, r_cn, r_d, valid = project(*inputs, vm, Ks, W, H)
    keep = valid.reshape(-1, 1).to(torch.float64)
    loss = ((r_m2.reshape(-1, 2) * adj[0] * keep).sum() + (r_cn.reshape(-1, 3) * adj[1] * keep).sum()
            + (r_d.reshape(-1) * adj[2]).sum())
    expect = torch.autograd.grad(loss, inputs)
    for got, want in zip(out, expect):
        torch.testing.assert_close(got, want, rtol=1e-8, atol=1e-8)
