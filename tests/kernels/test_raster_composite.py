"""raster_composite_fwd / _bwd through their launchers on hand-made tile lists, against a torch loop."""

from __future__ import annotations

import pytest
import torch

from focusgs_warp.kernels import raster_binning as kb
from focusgs_warp.kernels import raster_composite as kc
from focusgs_warp.kernels import raster_project as kp
from focusgs_warp.kernels.generic import vec
from focusgs_warp.runtime import wp_float, wp_view

W, H, N = 20, 17, 7  # 2 x 2 tiles, partial on both axes


def _inputs(dtype, device):
    g = torch.Generator().manual_seed(2)
    m2 = torch.rand(N, 2, generator=g, dtype=torch.float64) * torch.tensor([W, H])
    m2[:3] = 4.5  # three near-opaque Gaussians in front on pixel (4, 4): the third would take T below T_MIN
    a = torch.rand(N, generator=g, dtype=torch.float64) * 0.3 + 0.05
    c = torch.rand(N, generator=g, dtype=torch.float64) * 0.3 + 0.05
    b = (torch.rand(N, generator=g, dtype=torch.float64) - 0.5) * 0.02
    conics = torch.stack([a, b, c], -1)
    depths = torch.rand(N, generator=g, dtype=torch.float64) + 1.0
    depths[:3] = torch.tensor([0.5, 0.6, 0.7])
    opac = torch.rand(N, generator=g, dtype=torch.float64) * 0.6 + 0.35
    opac[:3] = torch.tensor([0.999, 0.97, 0.999])  # alphas 0.99 (clamped), 0.97, 0.99
    colors = torch.rand(N, 3, generator=g, dtype=torch.float64)
    bg = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    return [t.to(dtype=dtype, device=device) for t in (m2, conics, depths, opac, colors, bg)]


def _twin(m2, conics, depths, opac, colors, bg):
    """Per-pixel front-to-back compositing in depth order (alpha <= 0.99, >= 1/255, stop before T <= 1e-4)."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=m2.dtype) + 0.5, torch.arange(W, dtype=m2.dtype) + 0.5, indexing="ij")
    px, py = xs.reshape(-1), ys.reshape(-1)
    T = torch.ones_like(px)
    rgb = torch.zeros(px.shape[0], 3, dtype=m2.dtype)
    d = torch.zeros_like(px)
    live = torch.ones_like(px, dtype=torch.bool)
    for n in torch.argsort(depths, stable=True).tolist():
        dx, dy = m2[n, 0] - px, m2[n, 1] - py
        sigma = 0.5 * (conics[n, 0] * dx * dx + conics[n, 2] * dy * dy) + conics[n, 1] * dx * dy
        alpha = torch.clamp(opac[n] * torch.exp(-sigma), max=kc.ALPHA_MAX)
        use = live & (sigma >= 0) & (alpha >= kp.ALPHA_MIN)
        stop = use & (T * (1 - alpha) <= kc.T_MIN)
        live = live & ~stop
        use = use & ~stop
        w = torch.where(use, alpha * T, torch.zeros_like(T))
        rgb = rgb + w[:, None] * colors[n]
        d = d + w * depths[n]
        T = torch.where(use, T * (1 - alpha), T)
    return rgb + T[:, None] * bg[0], d, 1 - T


def _tiles(depths, device):
    grid = kb.raster_grid(n_images=1, n_gaussians=N, width=W, height=H)
    order = torch.argsort(depths.cpu(), stable=True).to(torch.int32)
    slots = 1 << grid.tile_bits
    pair_ids = order.repeat(grid.tiles_per_image).to(device)  # every Gaussian in every tile
    start = (torch.arange(slots, dtype=torch.int32) * N).to(device)
    end = start + N
    keep = (start, end, pair_ids)
    return kb.raster_tiles(grid, wp_view(start), wp_view(end), wp_view(pair_ids)), keep


def _all_tiles(device):
    return wp_view(torch.arange(4, dtype=torch.int32, device=device))  # the one image's 2 x 2 tiles


def _cutoffs(opac):
    out = torch.empty_like(opac)
    kc.raster_composite_cutoffs_launch(wp_view(opac), wp_view(out))
    return out


def _run_fwd(inputs, device, cutoffs=None):
    m2, conics, depths, opac, colors, bg = inputs
    cutoffs = _cutoffs(opac) if cutoffs is None else cutoffs
    s = wp_float(m2.dtype)
    tiles, keep = _tiles(depths, device)
    splats = kp.raster_splats(wp_view(m2, vec(2, s)), wp_view(conics, vec(3, s)), wp_view(depths))
    rgb = torch.empty(H * W, 3, dtype=m2.dtype, device=device)
    depth = torch.empty(H * W, dtype=m2.dtype, device=device)
    alpha = torch.empty(H * W, dtype=m2.dtype, device=device)
    last_ids = torch.empty(H * W, dtype=torch.int32, device=device)
    tile_last = torch.full((4,), -1, dtype=torch.int32, device=device)
    kc.raster_composite_fwd_launch(tiles, _all_tiles(device), splats, wp_view(opac), wp_view(cutoffs),
                                   wp_view(colors, vec(3, s)), wp_view(bg, vec(3, s)),
                                   kc.raster_image(wp_view(rgb, vec(3, s)), wp_view(depth), wp_view(alpha)),
                                   wp_view(last_ids), wp_view(tile_last))
    return (rgb, depth, alpha, last_ids, tile_last), (tiles, splats, keep)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fwd_matches_torch_loop(device, wdev, dtype):
    """rgb, depth and alpha of every pixel equal the per-pixel loop; last_ids index into the tile list."""
    inputs = _inputs(dtype, device)
    (rgb, depth, alpha, last_ids, tile_last), _ = _run_fwd(inputs, device)
    e_rgb, e_d, e_a = _twin(*[t.cpu().double() for t in inputs])
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(rgb.cpu().double(), e_rgb, **tol)
    torch.testing.assert_close(depth.cpu().double(), e_d, **tol)
    torch.testing.assert_close(alpha.cpu().double(), e_a, **tol)
    assert (alpha > 0.5).any() and (alpha < 0.1).any()
    assert abs(float(alpha[4 * W + 4]) - (1 - 0.01 * 0.03)) < 1e-5  # stopped before the third (1 - 3e-6)
    assert int(last_ids.max()) <= int(tile_last.max()) < 4 * N


def test_bwd_matches_torch_autograd(device, wdev):
    """The compositing VJP for random cotangents equals torch autograd of the loop (float64)."""
    inputs = _inputs(torch.float64, device)
    m2, conics, depths, opac, colors, bg = inputs
    (rgb, depth, alpha, last_ids, tile_last), (tiles, splats, _keep) = _run_fwd(inputs, device)
    g = torch.Generator().manual_seed(9)
    adj = [torch.randn(t.shape, generator=g, dtype=torch.float64).to(device) for t in (rgb, depth, alpha)]
    out = [torch.zeros_like(t) for t in (m2, conics, depths, opac, colors)]
    v3 = vec(3, wp_float(torch.float64))
    kc.raster_composite_bwd_launch(
        tiles, _all_tiles(device), wp_view(tile_last), splats, wp_view(opac), wp_view(_cutoffs(opac)),
        wp_view(colors, v3), wp_view(bg, v3), wp_view(alpha), wp_view(last_ids),
        kc.raster_image(wp_view(adj[0], v3), wp_view(adj[1]), wp_view(adj[2])),
        kp.raster_splats(wp_view(out[0], vec(2, wp_float(torch.float64))), wp_view(out[1], v3), wp_view(out[2])),
        wp_view(out[3]), wp_view(out[4], v3))
    leaves = [t.detach().cpu().clone().requires_grad_(True) for t in (m2, conics, depths, opac, colors)]
    e = _twin(*leaves, bg.cpu())
    loss = sum((a.cpu() * b).sum() for a, b in zip(adj, e))
    expect = torch.autograd.grad(loss, leaves)
    for got, want in zip(out, expect):
        torch.testing.assert_close(got.cpu(), want, rtol=1e-8, atol=1e-9)
    assert float(expect[0].abs().max()) > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cutoffs_are_ln_255_o_plus_the_margin(device, wdev, dtype):
    opac = torch.tensor([1 / 255, 0.01, 0.5, 0.99], dtype=dtype, device=device)
    expected = torch.log(255 * opac.cpu().double()) + kc.CUTOFF_MARGIN
    torch.testing.assert_close(_cutoffs(opac).cpu().double(), expected, rtol=1e-6, atol=1e-6)


def test_the_cpu_skip_test_drops_only_steps_the_exact_test_drops(device, wdev):
    """Images with the cutoffs equal, bit for bit, images with no skip (cutoffs +inf); cutoffs below ln(255 o)
    change them, so the kernel does read them on CPU."""
    inputs = _inputs(torch.float32, device)
    opac = inputs[3]
    with_skip = _run_fwd(inputs, device)[0]
    no_skip = _run_fwd(inputs, device, cutoffs=torch.full_like(opac, float("inf")))[0]
    for a, b in zip(with_skip[:3], no_skip[:3]):
        assert torch.equal(a, b)
    if torch.device(device).type == "cpu":
        too_low = _run_fwd(inputs, device, cutoffs=_cutoffs(opac) - 2.0)[0]
        assert not torch.equal(too_low[2], no_skip[2])
