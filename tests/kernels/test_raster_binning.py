"""raster_bin_count / _emit / _ranges (+ the sort) through their launchers against brute force over pixels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from focusgs_warp.kernels import raster_binning as kb
from focusgs_warp.kernels import raster_project as kp
from focusgs_warp.kernels.generic import vec
from focusgs_warp.runtime import wp_float, wp_view

W, H = 37, 20  # 3 x 2 tiles, the last column and row partial


def _splats(n_views, n, device, dtype=torch.float32):
    g = torch.Generator().manual_seed(11)
    m2 = (torch.rand(n_views * n, 2, generator=g, dtype=torch.float64) * torch.tensor([W + 10.0, H + 10.0]) - 5)
    ext = torch.rand(n_views * n, 2, generator=g, dtype=torch.float64) * 12
    ext[::5] = 0.0  # culled pairs
    depth = torch.rand(n_views * n, generator=g, dtype=torch.float64) + 0.5
    depth[3] = depth[4]  # a tie keeps pair order
    return [t.to(dtype=dtype, device=device) for t in (m2, ext, depth)]


def _brute_tiles(m, e):
    """Tiles holding a pixel whose centre lies in the box [m - e, m + e] (empty when e <= 0)."""
    if e[0] <= 0:
        return set()
    xs = np.arange(W) + 0.5
    ys = np.arange(H) + 0.5
    inx = xs[(xs >= m[0] - e[0]) & (xs <= m[0] + e[0])] - 0.5
    iny = ys[(ys >= m[1] - e[1]) & (ys <= m[1] + e[1])] - 0.5
    return {(int(y) // kb.TILE, int(x) // kb.TILE) for y in iny for x in inx}


def _count(grid, m2, ext, depth, image_view, image_range, device):
    s = wp_float(m2.dtype)
    conics = torch.empty(0, 3, dtype=m2.dtype, device=device)  # not read by the binning
    splats = kp.raster_splats(wp_view(m2, vec(2, s)), wp_view(conics, vec(3, s)), wp_view(depth))
    counts = torch.zeros(image_view.shape[0] * grid.n_gaussians, dtype=torch.int32, device=device)
    ext_wp = wp_view(ext, vec(2, s))
    kb.raster_bin_count_launch(grid, splats, ext_wp, wp_view(image_view), wp_view(image_range, wp.vec2i),
                               wp_view(counts))
    return splats, ext_wp, counts


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_count_matches_brute_force(device, wdev, dtype):
    """counts[image * N + n] = tiles touched inside the image's Gaussian range, 0 outside it."""
    n = 12
    m2, ext, depth = _splats(2, n, device, dtype)
    image_view = torch.tensor([0, 1, 1], dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n], [0, n], [4, 9]], dtype=torch.int32, device=device)
    grid = kb.raster_grid(n_images=3, n_gaussians=n, width=W, height=H)
    assert (grid.tiles_x, grid.tiles_per_image, grid.tile_bits) == (3, 6, 3)
    _, _, counts = _count(grid, m2, ext, depth, image_view, image_range, device)
    m2n, extn = m2.cpu().numpy(), ext.cpu().numpy()
    expect = []
    for img, (view, (lo, hi)) in enumerate(zip([0, 1, 1], [(0, n), (0, n), (4, 9)])):
        for g in range(n):
            pair = view * n + g
            expect.append(len(_brute_tiles(m2n[pair], extn[pair])) if lo <= g < hi else 0)
    assert counts.cpu().tolist() == expect and sum(expect) > 0


def test_emit_sort_ranges_list_each_tile_by_depth(device, wdev):
    """After emit + sort + ranges, tile slot s lists exactly its pairs, nearest first (ties in pair order)."""
    n = 12
    m2, ext, depth = _splats(1, n, device)
    image_view = torch.zeros(1, dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n]], dtype=torch.int32, device=device)
    grid = kb.raster_grid(n_images=1, n_gaussians=n, width=W, height=H)
    splats, ext_wp, counts = _count(grid, m2, ext, depth, image_view, image_range, device)
    offsets = torch.cumsum(counts, 0, dtype=torch.int32) - counts
    n_isect = int(counts.sum())
    keys = torch.empty(2 * n_isect, dtype=torch.int64, device=device)
    ids = torch.empty(2 * n_isect, dtype=torch.int32, device=device)
    keys_wp, ids_wp = wp_view(keys), wp_view(ids)
    kb.raster_bin_emit_launch(grid, splats, ext_wp, wp_view(image_view), wp_view(counts), wp_view(offsets),
                              keys_wp, ids_wp)
    kb.raster_bin_sort(keys_wp, ids_wp, n_isect, end_bit=32 + grid.tile_bits + 1)
    start = torch.zeros(1 << grid.tile_bits, dtype=torch.int32, device=device)
    end = torch.zeros_like(start)
    kb.raster_bin_ranges_launch(keys_wp, n_isect, wp_view(start), wp_view(end))
    ids, start, end = ids[:n_isect].cpu().tolist(), start.cpu().tolist(), end.cpu().tolist()
    m2n, extn, dn = m2.cpu().numpy(), ext.cpu().numpy(), depth.cpu().numpy()
    for ty in range(2):
        for tx in range(3):
            mine = [p for p in range(n) if (ty, tx) in _brute_tiles(m2n[p], extn[p])]
            expect = sorted(mine, key=lambda p: (dn[p], p))
            slot = ty * 3 + tx
            assert ids[start[slot]:end[slot]] == expect


def test_ranges_of_hand_made_keys(device, wdev):
    """Slots 0, 2, 5 own runs [0, 2), [2, 3), [3, 6); untouched slots keep their (zero) contents."""
    slots = np.array([0, 0, 2, 5, 5, 5], dtype=np.int64)
    keys = torch.from_numpy(slots << 32).to(device)
    start = torch.zeros(8, dtype=torch.int32, device=device)
    end = torch.zeros(8, dtype=torch.int32, device=device)
    kb.raster_bin_ranges_launch(wp_view(keys), 6, wp_view(start), wp_view(end))
    assert start.cpu().tolist() == [0, 0, 2, 0, 0, 3, 0, 0]
    assert end.cpu().tolist() == [2, 0, 3, 0, 0, 6, 0, 0]
