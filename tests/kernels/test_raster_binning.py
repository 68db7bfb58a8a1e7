"""raster_bin_count / _emit / _ranges (+ the sort) through their launchers against numpy references: the tile
boxes by brute force over pixels, the ellipse test by its closed-form rectangle minimum, and no composited pixel
lost (brute force over pixels); with the test off (``ellipse_test=False``) every box tile."""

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


def _conics_and_extents(angle, sd, opac):
    """Conics of 2D covariances with standard deviations ``sd`` [P, 2] turned by ``angle`` [P] (plus 0.3 px^2, as
    the projection's eps2d), and their opacity-aware extents as the projection writes them (float64)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    rot = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)
    cov = rot @ torch.diag_embed(sd ** 2) @ rot.transpose(-1, -2) + 0.3 * torch.eye(2, dtype=torch.float64)
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    conics = torch.stack([cov[:, 1, 1] / det, -cov[:, 0, 1] / det, cov[:, 0, 0] / det], -1)
    k = torch.sqrt(2 * torch.log(255 * opac))
    return conics, torch.stack([k * cov[:, 0, 0].sqrt(), k * cov[:, 1, 1].sqrt()], -1)


def _splats(n_views, n, device, dtype=torch.float32):
    """Random projected pairs: centres around the image, anisotropic 2D covariances (conics) with their
    opacity-aware extents as the projection writes them, every 5th pair culled (extent 0)."""
    g = torch.Generator().manual_seed(11)
    m2 = (torch.rand(n_views * n, 2, generator=g, dtype=torch.float64) * torch.tensor([W + 10.0, H + 10.0]) - 5)
    angle = torch.rand(n_views * n, generator=g, dtype=torch.float64) * np.pi
    sd = torch.rand(n_views * n, 2, generator=g, dtype=torch.float64) * torch.tensor([5.0, 1.0]) + torch.tensor([0.5, 0.3])
    opac = torch.rand(n, generator=g, dtype=torch.float64) * 0.95 + 0.05
    conics, ext = _conics_and_extents(angle, sd, opac.repeat(n_views))
    ext[::5] = 0.0  # culled pairs
    depth = torch.rand(n_views * n, generator=g, dtype=torch.float64) + 0.5
    depth[3] = depth[4]  # a tie keeps pair order
    return [t.to(dtype=dtype, device=device) for t in (m2, conics, opac, ext, depth)]


def _box_tiles(m, e, w=W, h=H):
    """Tiles holding a pixel whose centre lies in the box [m - e, m + e] (empty when e <= 0)."""
    if e[0] <= 0:
        return set()
    xs = np.arange(w) + 0.5
    ys = np.arange(h) + 0.5
    inx = xs[(xs >= m[0] - e[0]) & (xs <= m[0] + e[0])] - 0.5
    iny = ys[(ys >= m[1] - e[1]) & (ys <= m[1] + e[1])] - 0.5
    return {(int(y) // kb.TILE, int(x) // kb.TILE) for y in iny for x in inx}


def _rect_min(m, c, x0, x1, y0, y1):
    """min over [x0, x1] x [y0, y1] of 0.5 d^T C d, d = m - p (numpy float64): 0 inside, else the least of
    the four corners and of the sides' interior stationary points."""
    def sig(px, py):
        dx, dy = m[0] - px, m[1] - py
        return 0.5 * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy
    if x0 <= m[0] <= x1 and y0 <= m[1] <= y1:
        return 0.0
    cands = [sig(x, y) for x in (x0, x1) for y in (y0, y1)]
    for x in (x0, x1):  # d sigma / d py = 0 on a vertical side
        py = m[1] + c[1] * (m[0] - x) / c[2]
        if y0 < py < y1:
            cands.append(sig(x, py))
    for y in (y0, y1):
        px = m[0] + c[1] * (m[1] - y) / c[0]
        if x0 < px < x1:
            cands.append(sig(px, y))
    return min(cands)


def _ref_tiles(m, c, o, e, w=W, h=H):
    """The box's tiles whose pixel-centre rectangle the ellipse at the cut-off reaches (kernel's margin)."""
    level = np.log(255 * o) * (1 + kb.LEVEL_MARGIN) + kb.LEVEL_MARGIN
    out = set()
    for ty, tx in _box_tiles(m, e, w, h):
        x0, y0 = tx * kb.TILE + 0.5, ty * kb.TILE + 0.5
        x1, y1 = min(tx * kb.TILE + kb.TILE, w) - 0.5, min(ty * kb.TILE + kb.TILE, h) - 0.5
        if _rect_min(m, c, x0, x1, y0, y1) <= level:
            out.add((ty, tx))
    return out


def _composited_tiles(m, c, o, e, w=W, h=H):
    """Tiles with a pixel centre that compositing would draw (in the box, alpha = o exp(-sigma) >= 1/255)."""
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dx, dy = m[0] - xs, m[1] - ys
    sigma = 0.5 * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy
    drawn = (o * np.exp(-sigma) >= 1 / 255) & (np.abs(dx) <= e[0]) & (np.abs(dy) <= e[1])
    return {(int(y) // kb.TILE, int(x) // kb.TILE) for y, x in zip(*np.nonzero(drawn))}


def _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device):
    s = wp_float(m2.dtype)
    splats = kp.raster_splats(wp_view(m2, vec(2, s)), wp_view(conics, vec(3, s)), wp_view(depth))
    counts = torch.zeros(image_view.shape[0] * grid.n_gaussians, dtype=torch.int32, device=device)
    ext_wp = wp_view(ext, vec(2, s))
    kb.raster_bin_count_launch(grid, splats, ext_wp, wp_view(opac), wp_view(image_view),
                               wp_view(image_range, wp.vec2i), wp_view(counts))
    return splats, ext_wp, counts


def _numpy(*tensors):
    return [t.cpu().double().numpy() for t in tensors]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_count_matches_brute_force(device, wdev, dtype):
    """counts[image * N + n] = tiles touched inside the image's Gaussian range, 0 outside it."""
    n = 12
    m2, conics, opac, ext, depth = _splats(2, n, device, dtype)
    image_view = torch.tensor([0, 1, 1], dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n], [0, n], [4, 9]], dtype=torch.int32, device=device)
    grid = kb.raster_grid(n_images=3, n_gaussians=n, width=W, height=H)
    assert (grid.tiles_x, grid.tiles_per_image, grid.tile_bits) == (3, 6, 3)
    _, _, counts = _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device)
    m2n, cn, on, extn = _numpy(m2, conics, opac, ext)
    expect, box = [], 0
    for img, (view, (lo, hi)) in enumerate(zip([0, 1, 1], [(0, n), (0, n), (4, 9)])):
        for g in range(n):
            pair = view * n + g
            tiles = _ref_tiles(m2n[pair], cn[pair], on[g], extn[pair]) if lo <= g < hi else set()
            assert _composited_tiles(m2n[pair], cn[pair], on[g], extn[pair]) <= tiles or not lo <= g < hi
            expect.append(len(tiles))
            box += len(_box_tiles(m2n[pair], extn[pair])) if lo <= g < hi else 0
    assert counts.cpu().tolist() == expect and sum(expect) > 0
    assert sum(expect) < box, "the ellipse test should drop some of the boxes' tiles"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_needles_at_every_angle_match_the_rectangle_minimum(device, wdev, dtype):
    """Thin and long ellipses (up to 120:1 standard deviations, every angle) over a 13 x 8 tile image: the kernel's
    row spans pick exactly the tiles whose pixel-centre rectangle the ellipse reaches (the numpy rectangle minimum
    in float64), which hold every composited tile; most box tiles are dropped."""
    w, h, n = 200, 120, 300
    g = torch.Generator().manual_seed(5)
    m2 = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w + 40.0, h + 40.0]) - 20
    angle = torch.rand(n, generator=g, dtype=torch.float64) * np.pi
    angle[:8] = torch.arange(8, dtype=torch.float64) * np.pi / 4  # axis-aligned and diagonal needles too
    sd = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([60.0, 0.5]) + torch.tensor([1.0, 0.2])
    opac = torch.rand(n, generator=g, dtype=torch.float64) * 0.95 + 0.05
    conics, ext = _conics_and_extents(angle, sd, opac)
    depth = torch.ones(n, dtype=torch.float64)
    m2, conics, opac, ext, depth = [t.to(dtype=dtype, device=device) for t in (m2, conics, opac, ext, depth)]
    grid = kb.raster_grid(n_images=1, n_gaussians=n, width=w, height=h)
    image_view = torch.zeros(1, dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n]], dtype=torch.int32, device=device)
    _, _, counts = _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device)
    m2n, cn, on, extn = _numpy(m2, conics, opac, ext)
    ref = [_ref_tiles(m2n[p], cn[p], on[p], extn[p], w, h) for p in range(n)]
    drawn = [_composited_tiles(m2n[p], cn[p], on[p], extn[p], w, h) for p in range(n)]
    box = [len(_box_tiles(m2n[p], extn[p], w, h)) for p in range(n)]
    assert all(d <= r for d, r in zip(drawn, ref))
    assert counts.cpu().tolist() == [len(r) for r in ref]
    assert sum(len(r) for r in ref) < 0.6 * sum(box), "needles should drop most of their boxes' tiles"


def test_ellipse_test_keeps_every_composited_tile(device, wdev):
    """Over many random pairs, no tile in which compositing draws a pixel is dropped (brute force over
    pixels), and some box tiles are dropped."""
    n = 400
    m2, conics, opac, ext, depth = _splats(1, n, device)
    grid = kb.raster_grid(n_images=1, n_gaussians=n, width=W, height=H)
    image_view = torch.zeros(1, dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n]], dtype=torch.int32, device=device)
    _, _, counts = _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device)
    m2n, cn, on, extn = _numpy(m2, conics, opac, ext)
    counts = counts.cpu().tolist()
    drawn = [len(_composited_tiles(m2n[p], cn[p], on[p], extn[p])) for p in range(n)]
    box = [len(_box_tiles(m2n[p], extn[p])) for p in range(n)]
    assert all(d <= c <= b for d, c, b in zip(drawn, counts, box))
    assert sum(counts) < sum(box)


def test_box_test_counts_every_tile_of_the_box(device, wdev):
    """ellipse_test=False: counts are the boxes' tile counts (brute force over pixels), more than the ellipse's."""
    n = 400
    m2, conics, opac, ext, depth = _splats(1, n, device)
    image_view = torch.zeros(1, dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n]], dtype=torch.int32, device=device)
    grid = kb.raster_grid(n_images=1, n_gaussians=n, width=W, height=H, ellipse_test=False)
    assert grid.ellipse_test == 0 and kb.raster_grid(n_images=1, n_gaussians=n, width=W, height=H).ellipse_test == 1
    _, _, counts = _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device)
    m2n, cn, on, extn = _numpy(m2, conics, opac, ext)
    box = [len(_box_tiles(m2n[p], extn[p])) for p in range(n)]
    ellipse = [len(_ref_tiles(m2n[p], cn[p], on[p], extn[p])) for p in range(n)]
    assert counts.cpu().tolist() == box
    assert sum(box) > sum(ellipse)


def _tiles_of(ellipse_test: bool):
    """The reference tile set of either test: (m, c, o, e) -> {(ty, tx)}."""
    return _ref_tiles if ellipse_test else (lambda m, c, o, e: _box_tiles(m, e))


@pytest.mark.parametrize("ellipse_test", [True, False], ids=["ellipse", "box"])
def test_emit_sort_ranges_list_each_tile_by_depth(device, wdev, ellipse_test):
    """After emit + sort + ranges, tile slot s lists exactly its pairs, nearest first (ties in pair order)."""
    n = 12
    m2, conics, opac, ext, depth = _splats(1, n, device)
    image_view = torch.zeros(1, dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n]], dtype=torch.int32, device=device)
    grid = kb.raster_grid(n_images=1, n_gaussians=n, width=W, height=H, ellipse_test=ellipse_test)
    tiles_of = _tiles_of(ellipse_test)
    splats, ext_wp, counts = _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device)
    offsets = torch.cumsum(counts, 0, dtype=torch.int32) - counts
    n_isect = int(counts.sum())
    keys = torch.empty(2 * n_isect, dtype=torch.int64, device=device)
    ids = torch.empty(2 * n_isect, dtype=torch.int32, device=device)
    keys_wp, ids_wp = wp_view(keys), wp_view(ids)
    kb.raster_bin_emit_launch(grid, splats, ext_wp, wp_view(opac), wp_view(image_view), wp_view(counts),
                              wp_view(offsets), keys_wp, ids_wp)
    kb.raster_bin_sort(keys_wp, ids_wp, n_isect, end_bit=32 + grid.tile_bits + 1)
    start = torch.zeros(1 << grid.tile_bits, dtype=torch.int32, device=device)
    end = torch.zeros_like(start)
    kb.raster_bin_ranges_launch(keys_wp, n_isect, wp_view(start), wp_view(end))
    ids, start, end = ids[:n_isect].cpu().tolist(), start.cpu().tolist(), end.cpu().tolist()
    m2n, cn, on, extn, dn = _numpy(m2, conics, opac, ext, depth)
    for ty in range(2):
        for tx in range(3):
            mine = [p for p in range(n) if (ty, tx) in tiles_of(m2n[p], cn[p], on[p], extn[p])]
            expect = sorted(mine, key=lambda p: (dn[p], p))
            slot = ty * 3 + tx
            assert ids[start[slot]:end[slot]] == expect


def _one_image_box_counts(n, device):
    """``n`` random pairs in one image with the box test: the splats, the grid, the Warp views and the counts."""
    m2, conics, opac, ext, depth = _splats(1, n, device)
    image_view = torch.zeros(1, dtype=torch.int32, device=device)
    image_range = torch.tensor([[0, n]], dtype=torch.int32, device=device)
    grid = kb.raster_grid(n_images=1, n_gaussians=n, width=W, height=H, ellipse_test=False)
    splats, ext_wp, counts = _count(grid, m2, conics, opac, ext, depth, image_view, image_range, device)
    return m2, conics, opac, ext, depth, image_view, grid, splats, ext_wp, counts


def test_emit_writes_no_more_than_its_counts(device, wdev):
    """Counts short of the true tile count (a count/emit disagreement): each pair writes only its own slots, and the
    first ``count`` of them are its first tiles in emit order; nothing lands past the array's used part."""
    n = 12
    m2, conics, opac, ext, depth, image_view, grid, splats, ext_wp, counts = _one_image_box_counts(n, device)
    assert int(counts.max()) > 1, "the scene must have splats over several tiles"
    short = counts.clamp(max=1)
    offsets = torch.cumsum(short, 0, dtype=torch.int32) - short
    n_short = int(short.sum())
    keys = torch.full((n_short + 8,), -1, dtype=torch.int64, device=device)
    ids = torch.full((n_short + 8,), -1, dtype=torch.int32, device=device)
    kb.raster_bin_emit_launch(grid, splats, ext_wp, wp_view(opac), wp_view(image_view), wp_view(short),
                              wp_view(offsets), wp_view(keys), wp_view(ids))
    ids, keys = ids.cpu().tolist(), keys.cpu().tolist()
    assert ids[n_short:] == [-1] * 8 and keys[n_short:] == [-1] * 8
    m2n, _, _, extn, _ = _numpy(m2, conics, opac, ext, depth)
    for p in torch.nonzero(short.cpu()).flatten().tolist():
        j = int(offsets[p])
        ty, tx = min(_box_tiles(m2n[p], extn[p]))  # the loop runs rows, then columns: the first tile is the min
        assert ids[j] == p and (keys[j] >> 32) & ((1 << grid.tile_bits) - 1) == ty * 3 + tx


def test_emit_fills_slots_its_tiles_leave_short_with_a_key_past_every_tile(device, wdev):
    """Counts above the true tile count (the other count/emit disagreement): the slots the tile loop leaves empty get
    the past-the-end key, so after the sort every tile still lists exactly its pairs, the extra slots sort last and
    get no run, and the ranges write nothing outside the slot arrays (2026-12-21: on an H200 the Omni-like row died
    of an illegal memory access; uninitialised keys here would index the slot arrays at random)."""
    n = 12
    m2, conics, opac, ext, depth, image_view, grid, splats, ext_wp, counts = _one_image_box_counts(n, device)
    extra = torch.arange(n, device=device, dtype=torch.int32) % 3  # 0, 1 or 2 slots too many per pair
    long = counts + extra
    offsets = torch.cumsum(long, 0, dtype=torch.int32) - long
    n_long = int(long.sum())
    # garbage where the fill must write: a key of slot 2^20 and pair id -1
    keys = torch.full((2 * n_long,), 1 << 20 + 32, dtype=torch.int64, device=device)
    ids = torch.full((2 * n_long,), -1, dtype=torch.int32, device=device)
    keys_wp, ids_wp = wp_view(keys), wp_view(ids)
    kb.raster_bin_emit_launch(grid, splats, ext_wp, wp_view(opac), wp_view(image_view), wp_view(long),
                              wp_view(offsets), keys_wp, ids_wp)
    kb.raster_bin_sort(keys_wp, ids_wp, n_long, end_bit=32 + grid.tile_bits + kb.bit_length(2))
    n_slots = 1 << grid.tile_bits
    guard = 5  # the slot arrays are views of the first n_slots entries; the guard after them must stay -7
    start = torch.full((n_slots + guard,), -7, dtype=torch.int32, device=device)
    end = torch.full((n_slots + guard,), -7, dtype=torch.int32, device=device)
    start[:n_slots], end[:n_slots] = 0, 0
    kb.raster_bin_ranges_launch(keys_wp, n_long, wp_view(start[:n_slots]), wp_view(end[:n_slots]))
    keys, ids = keys[:n_long].cpu().tolist(), ids[:n_long].cpu().tolist()
    start, end = start.cpu().tolist(), end.cpu().tolist()
    assert start[n_slots:] == [-7] * guard and end[n_slots:] == [-7] * guard
    n_extra = int(extra.sum())
    past = 1 << grid.tile_bits + 32  # image 1 of a one-image grid
    assert keys[n_long - n_extra:] == [past] * n_extra, "the extra slots hold the past-the-end key and sort last"
    assert sorted(ids[n_long - n_extra:]) == sorted(p for p in range(n) for _ in range(int(extra[p])))
    assert max(end) == n_long - n_extra, "no tile's run reaches the extra slots"
    m2n, cn, on, extn, dn = _numpy(m2, conics, opac, ext, depth)
    for ty in range(2):
        for tx in range(3):
            mine = [p for p in range(n) if (ty, tx) in _box_tiles(m2n[p], extn[p])]
            slot = ty * 3 + tx
            assert ids[start[slot]:end[slot]] == sorted(mine, key=lambda p: (dn[p], p))


def test_ranges_of_hand_made_keys(device, wdev):
    """Slots 0, 2, 5 own runs [0, 2), [2, 3), [3, 6); untouched slots keep their (zero) contents."""
    slots = np.array([0, 0, 2, 5, 5, 5], dtype=np.int64)
    keys = torch.from_numpy(slots << 32).to(device)
    start = torch.zeros(8, dtype=torch.int32, device=device)
    end = torch.zeros(8, dtype=torch.int32, device=device)
    kb.raster_bin_ranges_launch(wp_view(keys), 6, wp_view(start), wp_view(end))
    assert start.cpu().tolist() == [0, 0, 2, 0, 0, 3, 0, 0]
    assert end.cpu().tolist() == [2, 0, 3, 0, 0, 6, 0, 0]


def test_ranges_skip_keys_outside_the_slot_arrays(device, wdev):
    """A negative key and keys of slots 8 and 2^30 (past the 8 slots) get no run and write nothing outside the
    arrays; the runs around them are kept: [1, 3) for slot 1, [3, 4) for slot 7."""
    slots = np.array([-1, 1, 1, 7, 8, 1 << 30], dtype=np.int64)
    keys = torch.from_numpy(slots << 32).to(device)
    start = torch.full((12,), -7, dtype=torch.int32, device=device)
    end = torch.full((12,), -7, dtype=torch.int32, device=device)
    start[:8], end[:8] = 0, 0
    kb.raster_bin_ranges_launch(wp_view(keys), 6, wp_view(start[:8]), wp_view(end[:8]))
    assert start.cpu().tolist() == [0, 1, 0, 0, 0, 0, 0, 3] + [-7] * 4
    assert end.cpu().tolist() == [0, 3, 0, 0, 0, 0, 0, 4] + [-7] * 4
