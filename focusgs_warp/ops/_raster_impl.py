"""Autograd functions and the binning step behind :func:`focusgs_warp.ops.rasterize`.

Buffers are torch tensors (torch's caching allocator on CUDA) viewed by Warp with
:func:`focusgs_warp.runtime.wp_view`. Every launch goes through the kernel's launcher, runs on the Warp
device of its input tensors and on torch's current CUDA stream.

On CPU, where Warp runs each launch on one thread, the compositing kernels are launched over groups of tiles
from :func:`focusgs_warp.runtime.cpu_launch_threads` threads (:func:`tile_groups`): the forward over every n-th
tile, the backward over whole views, so a view's tiles stay in one group, in order, and every per-pair cotangent
sums in the one-thread order. The per-Gaussian opacity and colour cotangents are summed per group and then
added, so they may differ from a one-thread run by float rounding. A backward of one view runs on one thread.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from focusgs_warp import runtime
from focusgs_warp.runtime import wp_view


def _vec(n: int, dtype: torch.dtype):
    from focusgs_warp.kernels.generic import vec

    return vec(n, runtime.wp_float(dtype))


def _mat(n: int, dtype: torch.dtype):
    from focusgs_warp.kernels.generic import mat

    return mat(n, n, runtime.wp_float(dtype))


def _splats(means2d, conics, depths):
    from focusgs_warp.kernels import raster_project as kp

    d = means2d.dtype
    return kp.raster_splats(wp_view(means2d, _vec(2, d)), wp_view(conics, _vec(3, d)), wp_view(depths))


def _camera_and_gaussians(means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d):
    from focusgs_warp.kernels import raster_project as kp

    d = means.dtype
    cam = kp.raster_camera(wp_view(viewmats, _mat(4, d)), wp_view(Ks, _mat(3, d)), width=width, height=height,
                           near=near, far=far, eps2d=eps2d)
    gaussians = kp.raster_gaussians(wp_view(means, _vec(3, d)), wp_view(quats, _vec(4, d)),
                                    wp_view(scales, _vec(3, d)), wp_view(opacities))
    return cam, gaussians


class Project(torch.autograd.Function):
    """(means, quats, scales) -> (means2d [V*N,2], conics [V*N,3], depths [V*N], extents [V*N,2])."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d):
        runtime.init()
        from focusgs_warp.kernels import raster_project as kp

        n, v = means.shape[0], viewmats.shape[0]
        opts = dict(dtype=means.dtype, device=means.device)
        means2d = torch.zeros(v * n, 2, **opts)
        conics = torch.zeros(v * n, 3, **opts)
        depths = torch.zeros(v * n, **opts)
        extents = torch.zeros(v * n, 2, **opts)
        args = (means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d)
        with runtime.stream_scope(means.device):
            cam, gaussians = _camera_and_gaussians(*args)
            kp.raster_project_fwd_launch(cam, gaussians, _splats(means2d, conics, depths),
                                         wp_view(extents, _vec(2, means.dtype)))
        ctx.save_for_backward(means, quats, scales, opacities, viewmats, Ks, extents)
        ctx.options = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(extents)
        return means2d, conics, depths, extents

    @staticmethod
    def backward(ctx, adj_means2d, adj_conics, adj_depths, _adj_extents):
        from focusgs_warp.kernels import raster_project as kp

        means, quats, scales, opacities, viewmats, Ks, extents = ctx.saved_tensors
        d = means.dtype
        adj_means = torch.zeros_like(means)
        adj_quats = torch.zeros_like(quats)
        adj_scales = torch.zeros_like(scales)
        with runtime.stream_scope(means.device):
            cam, gaussians = _camera_and_gaussians(means, quats, scales, opacities, viewmats, Ks, *ctx.options)
            adj_splats = _splats(_grad(adj_means2d, extents, 2), _grad(adj_conics, extents, 3),
                                 _grad(adj_depths, extents, None))
            kp.raster_project_bwd_launch(cam, gaussians, wp_view(extents, _vec(2, d)), adj_splats,
                                         wp_view(adj_means, _vec(3, d)), wp_view(adj_quats, _vec(4, d)),
                                         wp_view(adj_scales, _vec(3, d)))
        return adj_means, adj_quats, adj_scales, None, None, None, None, None, None, None, None


def _grad(g, like, cols):
    """A cotangent that autograd may pass as None -> zeros of the matching shape."""
    if g is not None:
        return g
    shape = (like.shape[0],) if cols is None else (like.shape[0], cols)
    return torch.zeros(shape, dtype=like.dtype, device=like.device)


@dataclass
class Binning:
    """Sorted (image, tile, depth) intersections and each tile's run in them."""

    tile_start: torch.Tensor  # int32 [I << tile_bits]
    tile_end: torch.Tensor  # int32 [I << tile_bits]
    pair_ids: torch.Tensor  # int32 [n_isect] (view * N + gaussian), sorted
    tile_bits: int
    tiles_x: int
    tiles_y: int
    n_images: int
    n_gaussians: int
    counts_per_image: torch.Tensor  # int64 [I]
    image_view: torch.Tensor  # int32 [I]: the view (camera) of each image
    visible: torch.Tensor  # int32 [V * N]: 1 where the pair touches at least one tile of some image


def bin_tiles(means2d, conics, opacities, extents, depths, image_view, image_range, n, width, height, *,
              ellipse_test: bool = True) -> Binning:
    """Count, emit and radix-sort the tile intersections of every image (no gradients): the tiles of each
    pair's extent box that its ellipse at the alpha cut-off reaches, or with ``ellipse_test=False`` every
    tile of the box (kernels/raster_binning.py)."""
    runtime.init()
    from focusgs_warp.kernels import raster_binning as kb

    n_images = image_view.shape[0]
    grid = kb.raster_grid(n_images=n_images, n_gaussians=n, width=width, height=height, ellipse_test=ellipse_test)
    image_bits = kb.bit_length(n_images + 1)  # image n_images is the past-the-end key (raster_past_end_key)
    if grid.tile_bits + image_bits > 31:
        raise ValueError(f"too many images x tiles for the 64-bit sort key: {n_images} images, "
                         f"{grid.tiles_per_image} tiles")
    device = means2d.device
    counts = torch.zeros(n_images * n, dtype=torch.int32, device=device)
    tile_start = torch.zeros(n_images << grid.tile_bits, dtype=torch.int32, device=device)
    tile_end = torch.zeros(n_images << grid.tile_bits, dtype=torch.int32, device=device)
    with runtime.stream_scope(device):
        splats = _splats(means2d, conics, depths)
        ext, opac = wp_view(extents, _vec(2, means2d.dtype)), wp_view(opacities)
        kb.raster_bin_count_launch(grid, splats, ext, opac, wp_view(image_view), wp_view(image_range, _ivec2()),
                                   wp_view(counts))
        offsets = torch.cumsum(counts, 0, dtype=torch.int32) - counts
        n_isect = int(counts.sum().item()) if n > 0 else 0
        keys = torch.empty(2 * max(n_isect, 1), dtype=torch.int64, device=device)
        pair_ids = torch.empty(2 * max(n_isect, 1), dtype=torch.int32, device=device)
        if n_isect > 0:
            keys_wp, ids_wp = wp_view(keys), wp_view(pair_ids)
            kb.raster_bin_emit_launch(grid, splats, ext, opac, wp_view(image_view), wp_view(counts),
                                      wp_view(offsets), keys_wp, ids_wp)
            kb.raster_bin_sort(keys_wp, ids_wp, n_isect, end_bit=32 + grid.tile_bits + image_bits)
            kb.raster_bin_ranges_launch(keys_wp, n_isect, wp_view(tile_start), wp_view(tile_end))
    per_pair = counts.view(n_images, n)
    visible = torch.zeros(means2d.shape[0], dtype=torch.int32, device=device)
    visible.index_add_(0, (image_view.long()[:, None] * n + torch.arange(n, device=device)).reshape(-1),
                       (per_pair > 0).to(torch.int32).reshape(-1))
    tiles_y = grid.tiles_per_image // grid.tiles_x
    return Binning(
        tile_start=tile_start, tile_end=tile_end, pair_ids=pair_ids[:n_isect], tile_bits=grid.tile_bits,
        tiles_x=grid.tiles_x, tiles_y=tiles_y, n_images=n_images, n_gaussians=n,
        counts_per_image=per_pair.sum(1, dtype=torch.int64), image_view=image_view,
        visible=(visible > 0).to(torch.int32))


def _ivec2():
    import warp as wp

    return wp.vec2i


def _tiles(b: Binning, width: int, height: int):
    """``RasterTiles`` of a binning (the backward pass reads its own ``tile_last`` instead of ``tile_end``)."""
    from focusgs_warp.kernels import raster_binning as kb

    grid = kb.raster_grid(n_images=b.n_images, n_gaussians=b.n_gaussians, width=width, height=height)
    return kb.raster_tiles(grid, wp_view(b.tile_start), wp_view(b.tile_end), wp_view(b.pair_ids))


def _image(rgb, depth, alpha):
    from focusgs_warp.kernels import raster_composite as kc

    return kc.raster_image(wp_view(rgb, _vec(3, rgb.dtype)), wp_view(depth), wp_view(alpha))


def tile_groups(b: Binning, device: torch.device, *, by_view: bool) -> list[torch.Tensor]:
    """The tile lists [int32, ``image * tiles + tile``] the compositing kernels are launched over: every tile in
    one list on CUDA and on one CPU thread. On CPU, up to ``cpu_launch_threads()`` lists: with ``by_view`` (the
    backward) the tiles of whole views (contiguous runs of the sorted view indices), in ascending order, so a
    view's per-pair sums keep their one-thread order; without (the forward) every ``n``-th tile, which balances
    cheap and dear rows."""
    per_image = b.tiles_x * b.tiles_y
    n_tiles = b.n_images * per_image
    threads = runtime.cpu_launch_threads() if device.type == "cpu" else 1
    if threads == 1 or n_tiles <= 1:
        return [torch.arange(n_tiles, dtype=torch.int32, device=device)]
    if not by_view:
        return [torch.arange(g, n_tiles, threads, dtype=torch.int32) for g in range(min(threads, n_tiles))]
    image_view = b.image_view.tolist()  # a CPU tensor here: no device read
    views = sorted(set(image_view))
    n_groups = min(threads, len(views))
    group_of = {v: i * n_groups // len(views) for i, v in enumerate(views)}
    images = [[] for _ in range(n_groups)]
    for image, v in enumerate(image_view):
        images[group_of[v]].append(image)
    tiles = torch.arange(per_image, dtype=torch.int32)
    return [(torch.tensor(g, dtype=torch.int32)[:, None] * per_image + tiles).reshape(-1) for g in images]


def _cutoffs(opacities: torch.Tensor) -> torch.Tensor:
    """Each Gaussian's CPU skip level ``ln(255 o) + margin`` (kernels/raster_composite.py); CUDA reads none."""
    from focusgs_warp.kernels import raster_composite as kc

    if opacities.device.type != "cpu":
        return opacities[:0]
    cutoffs = torch.empty_like(opacities)
    kc.raster_composite_cutoffs_launch(wp_view(opacities), wp_view(cutoffs))
    return cutoffs


def _launch_groups(kernel, dtype: torch.dtype, groups: list[torch.Tensor], launch) -> None:
    """``launch(group index, wp tile list)`` for every group: concurrently on CPU (one group = one launch)."""
    runtime.run_cpu_parts((kernel, dtype), [lambda i=i, g=g: launch(i, wp_view(g)) for i, g in enumerate(groups)])


class Composite(torch.autograd.Function):
    """(means2d, conics, depths, opacities, colors, backgrounds) -> rgb [I*H*W,3], depth, alpha [I*H*W]."""

    @staticmethod
    def forward(ctx, means2d, conics, depths, opacities, colors, backgrounds, binning: Binning, width, height):
        from focusgs_warp.kernels import raster_composite as kc

        b = binning
        pixels = b.n_images * height * width
        opts = dict(dtype=means2d.dtype, device=means2d.device)
        rgb = torch.empty(pixels, 3, **opts)
        depth = torch.empty(pixels, **opts)
        alpha = torch.empty(pixels, **opts)
        last_ids = torch.empty(pixels, dtype=torch.int32, device=means2d.device)
        tile_last = torch.full_like(b.tile_start, -1)
        v3 = _vec(3, means2d.dtype)
        cutoffs = _cutoffs(opacities)
        args = (_splats(means2d, conics, depths), wp_view(opacities), wp_view(cutoffs), wp_view(colors, v3),
                wp_view(backgrounds, v3), _image(rgb, depth, alpha), wp_view(last_ids), wp_view(tile_last))
        tiles = _tiles(b, width, height)
        with runtime.stream_scope(means2d.device):
            _launch_groups("raster_composite_fwd", means2d.dtype, tile_groups(b, means2d.device, by_view=False),
                           lambda _i, blocks: kc.raster_composite_fwd_launch(tiles, blocks, *args))
        ctx.save_for_backward(means2d, conics, depths, opacities, cutoffs, colors, backgrounds, alpha, last_ids,
                              tile_last)
        ctx.binning = binning
        ctx.size = (width, height)
        return rgb, depth, alpha

    @staticmethod
    def backward(ctx, adj_rgb, adj_depth, adj_alpha):
        from focusgs_warp.kernels import raster_composite as kc

        saved = ctx.saved_tensors
        means2d, conics, depths, opacities, cutoffs, colors, backgrounds, alpha, last_ids, tile_last = saved
        b = ctx.binning
        width, height = ctx.size
        adj_rgb = _grad(adj_rgb, alpha, 3).contiguous()
        adj_depth = _grad(adj_depth, alpha, None).contiguous()
        adj_alpha = _grad(adj_alpha, alpha, None).contiguous()
        adj_means2d = torch.zeros_like(means2d)
        adj_conics = torch.zeros_like(conics)
        adj_depths = torch.zeros_like(depths)
        adj_opacities = torch.zeros_like(opacities)
        adj_colors = torch.zeros_like(colors)
        v3 = _vec(3, means2d.dtype)
        groups = tile_groups(b, means2d.device, by_view=True)
        # per group: its own per-Gaussian cotangents (the first group's are the outputs), added after
        per_gaussian = [(adj_opacities, adj_colors)] + [(torch.zeros_like(opacities), torch.zeros_like(colors))
                                                        for _ in groups[1:]]
        args = (wp_view(tile_last), _splats(means2d, conics, depths), wp_view(opacities), wp_view(cutoffs),
                wp_view(colors, v3), wp_view(backgrounds, v3), wp_view(alpha), wp_view(last_ids),
                _image(adj_rgb, adj_depth, adj_alpha), _splats(adj_means2d, adj_conics, adj_depths))
        tiles = _tiles(b, width, height)
        with runtime.stream_scope(means2d.device):
            _launch_groups("raster_composite_bwd", means2d.dtype, groups,
                           lambda i, blocks: kc.raster_composite_bwd_launch(
                               tiles, blocks, *args, wp_view(per_gaussian[i][0]), wp_view(per_gaussian[i][1], v3)))
        for o, c in per_gaussian[1:]:
            adj_opacities += o
            adj_colors += c
        # rgb = ... + (1 - alpha) * background, per image
        t_final = (1.0 - alpha).view(b.n_images, -1, 1)
        adj_backgrounds = (t_final * adj_rgb.view(b.n_images, -1, 3)).sum(1)
        return adj_means2d, adj_conics, adj_depths, adj_opacities, adj_colors, adj_backgrounds, None, None, None
