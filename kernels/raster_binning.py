"""Tile binning: (image, Gaussian) pairs -> 16x16 tiles -> one radix sort on (image | tile | depth) keys.

An *image* is one (view, Gaussian range) combination: rendering G_base U G_comp and G_comp alone from
V views is 2V images over one set of projected pairs, with no concatenation copies. Image ``i`` uses
view ``image_view[i]`` and the Gaussians ``[image_range[i].x, image_range[i].y)``.

Key layout (int64, sorted over ``32 + tile_bits + image_bits`` bits):
``image << (tile_bits + 32) | tile << 32 | float32_bits(depth)``; depths are >= near_plane > 0, so
their IEEE bits sort like the numbers. The sort is stable: equal depths keep pair order.
"""

from types import SimpleNamespace

import warp as wp

wp.set_module_options({"enable_backward": False})

TILE = 16

_FLOAT_BITS = """
#if defined(__CUDA_ARCH__)
    return (int64_t)__float_as_uint(x);
#else
    union { float f; uint32_t u; } c;
    c.f = x;
    return (int64_t)c.u;
#endif
"""

@wp.func_native(_FLOAT_BITS)
def float_bits(x: wp.float32) -> wp.int64: ...

def _build(scalar):
    vec2 = wp.types.vector(2, scalar)

    @wp.func
    def tile_box(m: vec2, e: vec2, width: int, height: int) -> wp.vec4i:
        # pixels whose centre (i + 0.5) lies in [m - e, m + e], clamped to the image, as tile indices;
        # an empty box has x0 > x1 or y0 > y1. Clamping in float first keeps huge extents finite.
        lo_x = wp.max(m[0] - e[0] - scalar(0.5), scalar(-1.0))
        hi_x = wp.min(m[0] + e[0] - scalar(0.5), scalar(width))
        lo_y = wp.max(m[1] - e[1] - scalar(0.5), scalar(-1.0))
        hi_y = wp.min(m[1] + e[1] - scalar(0.5), scalar(height))
        x0 = wp.max(int(wp.ceil(lo_x)), 0)
        x1 = wp.min(int(wp.floor(hi_x)), width - 1)
        y0 = wp.max(int(wp.ceil(lo_y)), 0)
        y1 = wp.min(int(wp.floor(hi_y)), height - 1)
        if x0 > x1 or y0 > y1:
            return wp.vec4i(1, 0, 1, 0)
        return wp.vec4i(x0 // TILE, x1 // TILE, y0 // TILE, y1 // TILE)

    @wp.kernel
    def raster_bin_count(
        means2d: wp.array(dtype=vec2),
        extents: wp.array(dtype=vec2),
        image_view: wp.array(dtype=int),
        image_range: wp.array(dtype=wp.vec2i),
        n_gaussians: int,
        width: int,
        height: int,
        # outputs
        counts: wp.array(dtype=int),
    ):
        tid = wp.tid()
        img = tid // n_gaussians
        n = tid - img * n_gaussians
        r = image_range[img]
        if n < r[0] or n >= r[1]:
            return
        pair = image_view[img] * n_gaussians + n
        e = extents[pair]
        if e[0] <= scalar(0.0):
            return
        b = tile_box(means2d[pair], e, width, height)
        if b[0] > b[1] or b[2] > b[3]:
            return
        counts[tid] = (b[1] - b[0] + 1) * (b[3] - b[2] + 1)

    @wp.kernel
    def raster_bin_emit(
        means2d: wp.array(dtype=vec2),
        extents: wp.array(dtype=vec2),
        depths: wp.array(dtype=scalar),
        image_view: wp.array(dtype=int),
        counts: wp.array(dtype=int),
        offsets: wp.array(dtype=int),
        n_gaussians: int,
        width: int,
        height: int,
        tiles_x: int,
        tile_bits: int,
        # outputs
        keys: wp.array(dtype=wp.int64),
        pair_ids: wp.array(dtype=int),
    ):
        tid = wp.tid()
        if counts[tid] == 0:
            return
        img = tid // n_gaussians
        n = tid - img * n_gaussians
        pair = image_view[img] * n_gaussians + n
        b = tile_box(means2d[pair], extents[pair], width, height)
        dbits = float_bits(wp.float32(depths[pair]))
        head = wp.int64(img) << wp.int64(tile_bits + 32)
        j = offsets[tid]
        for ty in range(b[2], b[3] + 1):
            for tx in range(b[0], b[1] + 1):
                keys[j] = head | (wp.int64(ty * tiles_x + tx) << wp.int64(32)) | dbits
                pair_ids[j] = pair
                j += 1

    return SimpleNamespace(count=raster_bin_count, emit=raster_bin_emit)

KERNELS = {wp.float32: _build(wp.float32), wp.float64: _build(wp.float64)}

@wp.kernel
def raster_bin_ranges(
    keys: wp.array(dtype=wp.int64),
    n_isect: int,
    # outputs
    tile_start: wp.array(dtype=int),
    tile_end: wp.array(dtype=int),
):
    """Start/end of each (image, tile)'s run in the sorted keys; slots are ``image << tile_bits | tile``."""
    j = wp.tid()
    cur = int(keys[j] >> wp.int64(32))
    if j == 0:
        tile_start[cur] = 0
    else:
        prev = int(keys[j - 1] >> wp.int64(32))
        if prev != cur:
            tile_end[prev] = j
            tile_start[cur] = j
    if j == n_isect - 1:
        tile_end[cur] = n_isect

def bit_length(count: int) -> int:
    """Bits needed to store indices ``0 .. count - 1`` (at least 1)."""
    return max(1, (count - 1).bit_length())
