"""Front-to-back alpha compositing per pixel, forward and hand-written backward.

One thread per pixel of the launch's ``blocks`` (a list of tile indices ``image * tiles + tile``); threads
``256 k .. 256 k + 255`` are the 16x16 pixels of tile ``blocks[k]``, so a CUDA block is a tile and every thread
of a tile walks the same sorted list. On CPU, where Warp runs a launch on one thread, the op launches disjoint
tile lists from several threads (``focusgs_warp.ops._raster_impl``).
Constants are gsplat's: alpha = min(0.99, o exp(-sigma)), skipped below 1/255, and compositing stops
(excluding that Gaussian) once transmittance would fall to 1e-4 or below.

The depth channel is composited like a colour: ``depth = sum_i w_i z_i`` (not divided by alpha).

On CPU a step is skipped before its exponential when ``sigma > ln(255 o) + CUTOFF_MARGIN`` (per Gaussian, from
:func:`raster_composite_cutoffs`): such a step has ``alpha < 1/255`` and the exact test would skip it too, so
the images are the same; most of a tile's list lies outside most of its pixels' ellipses.

Backward walks each tile's list back to front, recovering T by division as gsplat does. On CUDA the
per-Gaussian gradients of the 32 pixels of a warp are summed with shuffles and added with one atomic
per warp (the loop is uniform over the tile for that reason); on CPU every pixel adds its own.

Kernels are generic over float32 / float64 (``kernels.generic``); ``RasterImage`` (rgb, depth, alpha per
pixel) exists once per float type and carries both the rendered image and its cotangent.
"""

from typing import Any

import warp as wp

from focusgs_warp.kernels.generic import fill_struct, float_struct, overload_floats, vec
from focusgs_warp.kernels.raster_binning import TILE, RasterGrid, RasterTiles
from focusgs_warp.kernels.raster_project import ALPHA_MIN, RasterSplats, raster_cutoff_level, raster_sigma

wp.set_module_options({"enable_backward": False})

ALPHA_MAX = 0.99
T_MIN = 1e-4
BLOCK = TILE * TILE
CUTOFF_MARGIN = 1e-3
"""Added to ``ln(255 o)`` for the CPU's skip test ``sigma > cutoff`` (before the exponential): far above the
float rounding of ``o exp(-sigma) < ALPHA_MIN``, so every skipped step is one the exact test would skip."""

RasterImage = float_struct("RasterImage", __name__, lambda s: {
    "rgb": wp.array(dtype=vec(3, s)),  # [I*H*W]
    "depth": wp.array(dtype=s),  # [I*H*W] metres
    "alpha": wp.array(dtype=s),  # [I*H*W]
})

_WARP_SUM = """
#if defined(__CUDA_ARCH__)
    for (int o = 16; o > 0; o >>= 1) x += __shfl_down_sync(0xffffffff, x, o);
#endif
    return x;
"""

_IS_LEADER = """
#if defined(__CUDA_ARCH__)
    return (threadIdx.x & 31) == 0;
#else
    return true;
#endif
"""

_ON_CUDA = """
#if defined(__CUDA_ARCH__)
    return true;
#else
    return false;
#endif
"""


# one native function, overloaded for both float types (Warp picks by argument type)
@wp.func_native(_WARP_SUM)
def raster_warp_sum(x: wp.float32) -> wp.float32: ...


@wp.func_native(_WARP_SUM)
def raster_warp_sum(x: wp.float64) -> wp.float64: ...  # noqa: F811


@wp.func_native(_IS_LEADER)
def raster_warp_leader(dummy: int) -> bool: ...


@wp.func_native(_ON_CUDA)
def raster_on_cuda(dummy: int) -> bool: ...


@wp.func
def raster_pixel_of(tid: int, grid: RasterGrid, blocks: wp.array(dtype=int)) -> wp.vec4i:
    # (image, tile slot within image, px, py) of thread tid of a launch over the listed tiles
    k = tid // BLOCK
    local = tid - k * BLOCK
    block = blocks[k]
    img = block // grid.tiles_per_image
    tile = block - img * grid.tiles_per_image
    ty = tile // grid.tiles_x
    tx = tile - ty * grid.tiles_x
    return wp.vec4i(img, tile, tx * TILE + local % TILE, ty * TILE + local // TILE)


@wp.func
def raster_offset_and_sigma(m: Any, c: Any, px: Any, py: Any):
    # (dx, dy, sigma) with d = mean2d - pixel centre, sigma = 0.5 d^T conic d
    dx = m[0] - px
    dy = m[1] - py
    return wp.vector(dx, dy, raster_sigma(c, dx, dy))


@wp.func
def raster_tile_view_base(tiles: RasterTiles, start: int, end: int) -> int:
    """``view * N`` of the tile's pairs (pair = view * N + n, and every pair of a tile comes from its image's one
    view): ``n = pair - base`` in the loops, not a per-step integer modulo."""
    base = int(0)
    if start < end:
        first = tiles.pair_ids[start]
        base = first - first % tiles.grid.n_gaussians
    return base


@wp.kernel
def raster_composite_cutoffs(
    opacities: wp.array(dtype=Any),
    # outputs
    cutoffs: wp.array(dtype=Any),
):
    n = wp.tid()
    cutoffs[n] = raster_cutoff_level(opacities[n]) + opacities.dtype(CUTOFF_MARGIN)


@wp.kernel
def raster_composite_fwd(
    tiles: RasterTiles,
    blocks: wp.array(dtype=int),
    splats: Any,
    opacities: wp.array(dtype=Any),
    cutoffs: wp.array(dtype=Any),
    colors: wp.array(dtype=Any),
    backgrounds: wp.array(dtype=Any),
    # outputs
    image: Any,
    last_ids: wp.array(dtype=int),
    tile_last: wp.array(dtype=int),
):
    tid = wp.tid()
    p = raster_pixel_of(tid, tiles.grid, blocks)
    if p[2] >= tiles.grid.width or p[3] >= tiles.grid.height:
        return
    slot = (p[0] << tiles.grid.tile_bits) + p[1]
    zero = opacities.dtype(0.0)
    px = type(zero)(p[2]) + type(zero)(0.5)
    py = type(zero)(p[3]) + type(zero)(0.5)
    T = type(zero)(1.0)
    rgb = wp.vector(zero, zero, zero)
    d = zero
    last = int(-1)
    start = tiles.tile_start[slot]
    end = tiles.tile_end[slot]
    base = raster_tile_view_base(tiles, start, end)
    for j in range(start, end):
        pair = tiles.pair_ids[j]
        n = pair - base
        sigma = raster_offset_and_sigma(splats.means2d[pair], splats.conics[pair], px, py)[2]
        if sigma < zero:
            continue
        if not raster_on_cuda(tid):  # CPU: most steps are far outside the ellipse; skip them before the exp
            if sigma > cutoffs[n]:
                continue
        alpha = wp.min(type(zero)(ALPHA_MAX), opacities[n] * wp.exp(-sigma))
        if alpha < type(zero)(ALPHA_MIN):
            continue
        next_T = T * (type(zero)(1.0) - alpha)
        if next_T <= type(zero)(T_MIN):
            break
        w = alpha * T
        rgb = rgb + colors[n] * w
        d = d + splats.depths[pair] * w
        T = next_T
        last = j
    pix = (p[0] * tiles.grid.height + p[3]) * tiles.grid.width + p[2]
    image.rgb[pix] = rgb + backgrounds[p[0]] * T
    image.depth[pix] = d
    image.alpha[pix] = type(zero)(1.0) - T
    last_ids[pix] = last
    if last >= 0:
        wp.atomic_max(tile_last, slot, last)


@wp.func
def raster_warp_sum3(v: Any):
    return wp.vector(raster_warp_sum(v[0]), raster_warp_sum(v[1]), raster_warp_sum(v[2]))


@wp.func
def raster_pixel_cotangents(p: wp.vec4i, grid: RasterGrid, out_alpha: Any, last_ids: wp.array(dtype=int),
                            adj_image: Any, backgrounds: Any):
    """(T_final, last, g_rgb, g_d, g_T) of pixel ``p``; zeros (and last = -1) for padding pixels of a tile."""
    zero = out_alpha.dtype(0.0)
    T_final = type(zero)(1.0)
    last = int(-1)
    g_rgb = wp.vector(zero, zero, zero)
    g_d = zero
    g_T = zero
    if p[2] < grid.width and p[3] < grid.height:
        pix = (p[0] * grid.height + p[3]) * grid.width + p[2]
        T_final = type(zero)(1.0) - out_alpha[pix]
        last = last_ids[pix]
        g_rgb = adj_image.rgb[pix]
        g_d = adj_image.depth[pix]
        # rgb gets T_final * background and alpha = 1 - T_final
        g_T = wp.dot(backgrounds[p[0]], g_rgb) - adj_image.alpha[pix]
    return T_final, last, g_rgb, g_d, g_T


@wp.func
def raster_splat_vjp(o: Any, vis: Any, v_alpha: Any, c: Any, dx: Any, dy: Any):
    """(adj mean2d, adj conic, adj opacity) of one splat at one pixel from the cotangent of its alpha."""
    zero = type(o)(0.0)
    v_m = wp.vector(zero, zero)
    v_c = wp.vector(zero, zero, zero)
    v_o = zero
    if o * vis <= type(o)(ALPHA_MAX):  # the clamped alpha has no gradient
        v_sigma = -o * vis * v_alpha
        half = type(o)(0.5)
        v_c = wp.vector(half * v_sigma * dx * dx, v_sigma * dx * dy, half * v_sigma * dy * dy)
        v_m = wp.vector(v_sigma * (c[0] * dx + c[1] * dy), v_sigma * (c[1] * dx + c[2] * dy))
        v_o = vis * v_alpha
    return v_m, v_c, v_o


@wp.func
def raster_scatter_adjoints(tid: int, valid: bool, pair: int, n: int, v_m: Any, v_c: Any, v_z: Any, v_o: Any,
                            v_col: Any, adj_splats: Any, adj_opacities: Any, adj_colors: Any):
    """Add one step's cotangents: summed over the warp's 32 lanes on CUDA (one atomic each), per pixel on CPU."""
    v_m = wp.vector(raster_warp_sum(v_m[0]), raster_warp_sum(v_m[1]))
    v_c = raster_warp_sum3(v_c)
    v_z = raster_warp_sum(v_z)
    v_o = raster_warp_sum(v_o)
    v_col = raster_warp_sum3(v_col)
    # on CPU only contributing pixels add; on CUDA the lane-0 sum always does
    if raster_warp_leader(tid) and (valid or raster_on_cuda(tid)):
        wp.atomic_add(adj_splats.means2d, pair, v_m)
        wp.atomic_add(adj_splats.conics, pair, v_c)
        wp.atomic_add(adj_splats.depths, pair, v_z)
        wp.atomic_add(adj_opacities, n, v_o)
        wp.atomic_add(adj_colors, n, v_col)


@wp.kernel
def raster_composite_bwd(
    tiles: RasterTiles,
    blocks: wp.array(dtype=int),
    tile_last: wp.array(dtype=int),
    splats: Any,
    opacities: wp.array(dtype=Any),
    cutoffs: wp.array(dtype=Any),
    colors: wp.array(dtype=Any),
    backgrounds: wp.array(dtype=Any),
    out_alpha: wp.array(dtype=Any),
    last_ids: wp.array(dtype=int),
    adj_image: Any,
    # outputs
    adj_splats: Any,
    adj_opacities: wp.array(dtype=Any),
    adj_colors: wp.array(dtype=Any),
):
    tid = wp.tid()
    p = raster_pixel_of(tid, tiles.grid, blocks)
    slot = (p[0] << tiles.grid.tile_bits) + p[1]
    zero = opacities.dtype(0.0)
    px = type(zero)(p[2]) + type(zero)(0.5)
    py = type(zero)(p[3]) + type(zero)(0.5)
    T_final, last, g_rgb, g_d, g_T = raster_pixel_cotangents(p, tiles.grid, out_alpha, last_ids, adj_image,
                                                             backgrounds)
    T = T_final
    acc_rgb = wp.vector(zero, zero, zero)
    acc_d = zero
    start = tiles.tile_start[slot]
    top = tile_last[slot]
    if not raster_on_cuda(tid):
        top = last  # no shuffles on CPU: a pixel starts at its own last contributor (later steps add nothing)
    base = raster_tile_view_base(tiles, start, top + 1)
    # uniform over the tile on CUDA: every thread runs every step so warp shuffles see all 32 lanes
    for step in range(top - start + 1):
        j = top - step
        pair = tiles.pair_ids[j]
        n = pair - base
        c = splats.conics[pair]
        off = raster_offset_and_sigma(splats.means2d[pair], c, px, py)
        if not raster_on_cuda(tid):  # CPU: a step that adds nothing is skipped (no lanes to keep in step)
            if off[2] < zero or off[2] > cutoffs[n]:
                continue
        vis = wp.exp(-off[2])
        o = opacities[n]
        alpha = wp.min(type(zero)(ALPHA_MAX), o * vis)
        valid = j <= last and off[2] >= zero and alpha >= type(zero)(ALPHA_MIN)
        v_m = wp.vector(zero, zero)
        v_c = wp.vector(zero, zero, zero)
        v_z = zero
        v_o = zero
        v_col = wp.vector(zero, zero, zero)
        if valid:
            ra = type(zero)(1.0) / (type(zero)(1.0) - alpha)
            T = T * ra
            fac = alpha * T
            col = colors[n]
            z = splats.depths[pair]
            v_col = g_rgb * fac
            v_z = g_d * fac
            v_alpha = wp.dot(col * T - acc_rgb * ra, g_rgb) + (z * T - acc_d * ra) * g_d
            v_alpha = v_alpha - T_final * ra * g_T
            acc_rgb = acc_rgb + col * fac
            acc_d = acc_d + z * fac
            v_m, v_c, v_o = raster_splat_vjp(o, vis, v_alpha, c, off[0], off[1])
        raster_scatter_adjoints(tid, valid, pair, n, v_m, v_c, v_z, v_o, v_col, adj_splats, adj_opacities,
                                adj_colors)


def _scalars(s):
    return {"opacities": wp.array(dtype=s), "cutoffs": wp.array(dtype=s), "colors": wp.array(dtype=vec(3, s)),
            "backgrounds": wp.array(dtype=vec(3, s)), "splats": RasterSplats[s]}


overload_floats(raster_composite_fwd, lambda s: {**_scalars(s), "image": RasterImage[s]})
overload_floats(raster_composite_cutoffs, lambda s: {"opacities": wp.array(dtype=s), "cutoffs": wp.array(dtype=s)})
overload_floats(raster_composite_bwd, lambda s: {
    **_scalars(s), "out_alpha": wp.array(dtype=s), "adj_image": RasterImage[s], "adj_splats": RasterSplats[s],
    "adj_opacities": wp.array(dtype=s), "adj_colors": wp.array(dtype=vec(3, s))})


# ---------------------------------------------------------------------------------------------------------
# Parameter pack and launchers (one per kernel: ``<kernel>_launch``)
# ---------------------------------------------------------------------------------------------------------
def raster_image(rgb: wp.array, depth: wp.array, alpha: wp.array):
    """``RasterImage`` of ``rgb [P] vec3``, ``depth [P]``, ``alpha [P]`` (or their cotangents), P = I*H*W."""
    return fill_struct(RasterImage[depth.dtype], rgb=rgb, depth=depth, alpha=alpha)


def raster_composite_cutoffs_launch(opacities: wp.array, cutoffs: wp.array) -> None:
    """``cutoffs[n] = ln(255 o_n) + CUTOFF_MARGIN`` (the compositing kernels' CPU skip test; unread on CUDA)."""
    if opacities.shape[0]:
        wp.launch(raster_composite_cutoffs, dim=opacities.shape[0], inputs=[opacities], outputs=[cutoffs],
                  device=opacities.device)


def raster_composite_fwd_launch(tiles, blocks: wp.array, splats, opacities: wp.array, cutoffs: wp.array,
                                colors: wp.array, backgrounds: wp.array, image, last_ids: wp.array,
                                tile_last: wp.array) -> None:
    """Composite every pixel of the listed tiles (``blocks``: distinct int32 ``image * tiles + tile``) into
    ``image``; ``tile_last`` must hold -1 (max of ``last_ids``). Launches over disjoint tile lists write disjoint
    pixels and tiles. ``cutoffs``: :func:`raster_composite_cutoffs_launch`'s, on CPU (any array on CUDA)."""
    if blocks.shape[0] == 0:
        return
    wp.launch(raster_composite_fwd, dim=blocks.shape[0] * BLOCK, block_dim=BLOCK, device=last_ids.device,
              inputs=[tiles, blocks, splats, opacities, cutoffs, colors, backgrounds],
              outputs=[image, last_ids, tile_last])


def raster_composite_bwd_launch(tiles, blocks: wp.array, tile_last: wp.array, splats, opacities: wp.array,
                                cutoffs: wp.array, colors: wp.array, backgrounds: wp.array, out_alpha: wp.array,
                                last_ids: wp.array, adj_image, adj_splats, adj_opacities: wp.array,
                                adj_colors: wp.array) -> None:
    """Accumulate the compositing VJP of the listed tiles into zero-initialised ``adj_splats`` (per pair: shared
    by the tiles of one view's images), ``adj_opacities`` and ``adj_colors`` (per Gaussian: shared by all)."""
    if blocks.shape[0] == 0:
        return
    wp.launch(raster_composite_bwd, dim=blocks.shape[0] * BLOCK, block_dim=BLOCK, device=last_ids.device,
              inputs=[tiles, blocks, tile_last, splats, opacities, cutoffs, colors, backgrounds, out_alpha,
                      last_ids, adj_image],
              outputs=[adj_splats, adj_opacities, adj_colors])
