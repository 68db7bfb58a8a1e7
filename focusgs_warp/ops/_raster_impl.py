"""Autograd functions and the binning step behind :func:`focusgs_warp.ops.rasterize`.

Buffers are torch tensors (torch's caching allocator on CUDA) viewed by Warp with ``wp.from_torch``.
Every launch runs on the Warp device of its input tensors and on torch's current CUDA stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from focusgs_warp import runtime

TILE = 16


def _wp(t: torch.Tensor, dtype=None):
    import warp as wp

    return wp.from_torch(t.detach().contiguous(), dtype=dtype, requires_grad=False)


def _types(dtype: torch.dtype):
    import warp as wp

    if dtype == torch.float64:
        return wp.float64, wp.vec2d, wp.vec3d, wp.vec4d, wp.mat33d, wp.mat44d
    return wp.float32, wp.vec2f, wp.vec3f, wp.vec4f, wp.mat33f, wp.mat44f


class Project(torch.autograd.Function):
    """(means, quats, scales) -> (means2d [V*N,2], conics [V*N,3], depths [V*N], extents [V*N,2])."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d):
        runtime.init()
        from focusgs_warp.kernels import raster_project as kp

        s, v2, v3, v4, m33, m44 = _types(means.dtype)
        n, v = means.shape[0], viewmats.shape[0]
        opts = dict(dtype=means.dtype, device=means.device)
        means2d = torch.zeros(v * n, 2, **opts)
        conics = torch.zeros(v * n, 3, **opts)
        depths = torch.zeros(v * n, **opts)
        extents = torch.zeros(v * n, 2, **opts)
        if n > 0:
            dev = runtime.warp_device(means.device)
            with runtime.stream_scope(means.device):
                kp.raster_project(
                    _wp(means, v3), _wp(quats, v4), _wp(scales, v3), _wp(opacities), _wp(viewmats, m44),
                    _wp(Ks, m33), width, height, s(near), s(far), s(eps2d),
                    _wp(means2d, v2), _wp(conics, v3), _wp(depths), _wp(extents, v2), device=dev)
        ctx.save_for_backward(means, quats, scales, viewmats, Ks, extents)
        ctx.size = (width, height, eps2d)
        ctx.mark_non_differentiable(extents)
        return means2d, conics, depths, extents

    @staticmethod
    def backward(ctx, adj_means2d, adj_conics, adj_depths, _adj_extents):
        from focusgs_warp.kernels import raster_project as kp

        means, quats, scales, viewmats, Ks, extents = ctx.saved_tensors
        width, height, eps2d = ctx.size
        s, v2, v3, v4, m33, m44 = _types(means.dtype)
        adj_means = torch.zeros_like(means)
        adj_quats = torch.zeros_like(quats)
        adj_scales = torch.zeros_like(scales)
        if means.shape[0] > 0:
            dev = runtime.warp_device(means.device)
            with runtime.stream_scope(means.device):
                kp.raster_project_backward(
                    _wp(means, v3), _wp(quats, v4), _wp(scales, v3), _wp(viewmats, m44), _wp(Ks, m33),
                    _wp(extents, v2), _wp(_grad(adj_means2d, extents, 2), v2), _wp(_grad(adj_conics, extents, 3), v3),
                    _wp(_grad(adj_depths, extents, None)), width, height, s(eps2d),
                    _wp(adj_means, v3), _wp(adj_quats, v4), _wp(adj_scales, v3), device=dev)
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
    visible: torch.Tensor  # int32 [V * N]: 1 where the pair touches at least one tile of some image


def bin_tiles(means2d, extents, depths, image_view, image_range, n, width, height) -> Binning:
    """Count, emit and radix-sort the tile intersections of every image (no gradients)."""
    runtime.init()
    import warp as wp

    from focusgs_warp.kernels import raster_binning as kb

    s, v2 = _types(means2d.dtype)[:2]
    n_images = image_view.shape[0]
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    tile_bits = kb.bit_length(tiles_x * tiles_y)
    image_bits = kb.bit_length(n_images)
    if tile_bits + image_bits > 31:
        raise ValueError(f"too many images x tiles for the 64-bit sort key: {n_images} images, "
                         f"{tiles_x * tiles_y} tiles")
    device = means2d.device
    dev = runtime.warp_device(device)
    counts = torch.zeros(n_images * n, dtype=torch.int32, device=device)
    tile_start = torch.zeros(n_images << tile_bits, dtype=torch.int32, device=device)
    tile_end = torch.zeros(n_images << tile_bits, dtype=torch.int32, device=device)
    with runtime.stream_scope(device):
        k = kb.KERNELS[s]
        if n > 0:
            wp.launch(k.count, dim=n_images * n, device=dev,
                      inputs=[_wp(means2d, v2), _wp(extents, v2), _wp(image_view), _wp(image_range, wp.vec2i),
                              n, width, height], outputs=[_wp(counts)])
        offsets = torch.cumsum(counts, 0, dtype=torch.int32) - counts
        n_isect = int(counts.sum().item()) if n > 0 else 0
        keys = torch.empty(2 * max(n_isect, 1), dtype=torch.int64, device=device)
        pair_ids = torch.empty(2 * max(n_isect, 1), dtype=torch.int32, device=device)
        if n_isect > 0:
            wp.launch(k.emit, dim=n_images * n, device=dev,
                      inputs=[_wp(means2d, v2), _wp(extents, v2), _wp(depths), _wp(image_view), _wp(counts),
                              _wp(offsets), n, width, height, tiles_x, tile_bits],
                      outputs=[_wp(keys), _wp(pair_ids)])
            keys_wp, ids_wp = _wp(keys), _wp(pair_ids)
            wp.utils.radix_sort_pairs(keys_wp, ids_wp, n_isect, end_bit=32 + tile_bits + image_bits)
            wp.launch(kb.raster_bin_ranges, dim=n_isect, device=dev, inputs=[keys_wp, n_isect],
                      outputs=[_wp(tile_start), _wp(tile_end)])
    per_pair = counts.view(n_images, n)
    visible = torch.zeros(means2d.shape[0], dtype=torch.int32, device=device)
    visible.index_add_(0, (image_view.long()[:, None] * n + torch.arange(n, device=device)).reshape(-1),
                       (per_pair > 0).to(torch.int32).reshape(-1))
    return Binning(
        tile_start=tile_start, tile_end=tile_end, pair_ids=pair_ids[:n_isect], tile_bits=tile_bits,
        tiles_x=tiles_x, tiles_y=tiles_y, n_images=n_images, n_gaussians=n,
        counts_per_image=per_pair.sum(1, dtype=torch.int64), visible=(visible > 0).to(torch.int32))



class Composite(torch.autograd.Function):
    """(means2d, conics, depths, opacities, colors, backgrounds) -> rgb [I*H*W,3], depth, alpha [I*H*W]."""

    @staticmethod
    def forward(ctx, means2d, conics, depths, opacities, colors, backgrounds, binning: Binning, width, height):
        import warp as wp

        from focusgs_warp.kernels import raster_composite as kc

        s, v2, v3 = _types(means2d.dtype)[:3]
        b = binning
        pixels = b.n_images * height * width
        opts = dict(dtype=means2d.dtype, device=means2d.device)
        rgb = torch.empty(pixels, 3, **opts)
        depth = torch.empty(pixels, **opts)
        alpha = torch.empty(pixels, **opts)
        last_ids = torch.empty(pixels, dtype=torch.int32, device=means2d.device)
        tile_last = torch.full_like(b.tile_start, -1)
        tiles = b.tiles_x * b.tiles_y
        with runtime.stream_scope(means2d.device):
            wp.launch(kc.KERNELS[s].fwd, dim=b.n_images * tiles * kc.BLOCK, block_dim=kc.BLOCK,
                      device=runtime.warp_device(means2d.device),
                      inputs=[_wp(b.tile_start), _wp(b.tile_end), _wp(b.pair_ids), _wp(means2d, v2), _wp(conics, v3),
                              _wp(depths), _wp(opacities), _wp(colors, v3), _wp(backgrounds, v3),
                              b.n_gaussians, width, height, b.tiles_x, tiles, b.tile_bits],
                      outputs=[_wp(rgb, v3), _wp(depth), _wp(alpha), _wp(last_ids), _wp(tile_last)])
        ctx.save_for_backward(means2d, conics, depths, opacities, colors, backgrounds, alpha, last_ids, tile_last)
        ctx.binning = binning
        ctx.size = (width, height)
        return rgb, depth, alpha

    @staticmethod
    def backward(ctx, adj_rgb, adj_depth, adj_alpha):
        import warp as wp

        from focusgs_warp.kernels import raster_composite as kc

        means2d, conics, depths, opacities, colors, backgrounds, alpha, last_ids, tile_last = ctx.saved_tensors
        b = ctx.binning
        width, height = ctx.size
        s, v2, v3 = _types(means2d.dtype)[:3]
        adj_rgb = _grad(adj_rgb, alpha, 3).contiguous()
        adj_depth = _grad(adj_depth, alpha, None).contiguous()
        adj_alpha = _grad(adj_alpha, alpha, None).contiguous()
        adj_means2d = torch.zeros_like(means2d)
        adj_conics = torch.zeros_like(conics)
        adj_depths = torch.zeros_like(depths)
        adj_opacities = torch.zeros_like(opacities)
        adj_colors = torch.zeros_like(colors)
        tiles = b.tiles_x * b.tiles_y
        with runtime.stream_scope(means2d.device):
            wp.launch(kc.KERNELS[s].bwd, dim=b.n_images * tiles * kc.BLOCK, block_dim=kc.BLOCK,
                      device=runtime.warp_device(means2d.device),
                      inputs=[_wp(b.tile_start), _wp(tile_last), _wp(b.pair_ids), _wp(means2d, v2), _wp(conics, v3),
                              _wp(depths), _wp(opacities), _wp(colors, v3), _wp(backgrounds, v3), _wp(alpha),
                              _wp(last_ids), _wp(adj_rgb, v3), _wp(adj_depth), _wp(adj_alpha),
                              b.n_gaussians, width, height, b.tiles_x, tiles, b.tile_bits],
                      outputs=[_wp(adj_means2d, v2), _wp(adj_conics, v3), _wp(adj_depths), _wp(adj_opacities),
                               _wp(adj_colors, v3)])
        # rgb = ... + (1 - alpha) * background, per image
        t_final = (1.0 - alpha).view(b.n_images, -1, 1)
        adj_backgrounds = (t_final * adj_rgb.view(b.n_images, -1, 3)).sum(1)
        return adj_means2d, adj_conics, adj_depths, adj_opacities, adj_colors, adj_backgrounds, None, None, None
