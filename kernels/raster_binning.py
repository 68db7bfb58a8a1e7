"""Tile binning: (image, Gaussian) pairs -> 16x16 tiles -> one radix sort on (image | tile | depth) keys.

An *image* is one (view, Gaussian range) combination: rendering G_base U G_comp and G_comp alone from
V views is 2V images over one set of projected pairs, with no concatenation copies. Image ``i`` uses
view ``image_view[i]`` and the Gaussians ``[image_range[i].x, image_range[i].y)``.

Key layout (int64, sorted over ``32 + tile_bits + image_bits`` bits, ``image_bits = bit_length(n_images + 1)``):
``image << (tile_bits + 32) | tile << 32 | float32_bits(depth)``; depths are >= near_plane > 0, so
their IEEE bits sort like the numbers. The sort is stable: equal depths keep pair order. A slot that the emit
kernel's tile loop leaves short of its count holds the past-the-end key (image ``n_images``), which sorts last and
gets no tile run.

Tile test (AccuTile-style, Speedy-Splat): a Gaussian goes to a tile of its extent box only when its
ellipse at the compositing cut-off (``0.5 d^T conic d <= ln(255 o)``, i.e. alpha >= 1/255) reaches the
rectangle of the tile's pixel centres (the level plus a relative margin of ``LEVEL_MARGIN`` for rounding), so a
skipped tile is one where compositing would have skipped every pixel anyway. The test is exact and costs one
interval per tile row: the x span of the ellipse cut by the row's strip of pixel centres (``raster_row_span``,
closed form), then two comparisons per tile. Until 2026-12-21 it minimised the quadratic form over each tile's
rectangle (four clamped side minima per tile), which made binning 1.25x to 2.7x slower than the plain box on an
H200. Images are unchanged; only the pairs drop.
``RasterGrid.ellipse_test = 0`` turns the test off: every tile of the extent box gets the Gaussian (gsplat
1.x), so the two can be timed against each other in one build.

Parameter packs (integer only, so one struct serves both float types): ``RasterGrid`` (image and tile
sizes) and ``RasterTiles`` (a grid plus each tile's run in the sorted pairs).
"""

from typing import Any

import warp as wp

from focusgs_warp.kernels.generic import fill_struct, overload_floats, vec
from focusgs_warp.kernels.raster_project import RasterSplats, raster_cutoff_level, raster_pair_index

wp.set_module_options({"enable_backward": False})

TILE = 16  # tile side in pixels (a CUDA block of compositing is one tile)
LEVEL_MARGIN = 1e-3  # relative slack on the cut-off level: rounding never drops a tile with a composited pixel


@wp.struct
class RasterGrid:
    """Image and tile sizes of one binning: ``n_images`` images of ``width x height`` px."""

    n_images: int
    n_gaussians: int
    width: int
    height: int
    tiles_x: int
    tiles_per_image: int
    tile_bits: int  # slots are ``image << tile_bits | tile``
    ellipse_test: int  # 1: a box tile needs the ellipse at the cut-off to reach it; 0: every box tile


@wp.struct
class RasterTiles:
    """Sorted (image, tile, depth) intersections: slot ``s`` owns ``pair_ids[tile_start[s]:tile_end[s]]``."""

    grid: RasterGrid
    tile_start: wp.array(dtype=int)
    tile_end: wp.array(dtype=int)
    pair_ids: wp.array(dtype=int)  # view * N + gaussian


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
def raster_float_bits(x: wp.float32) -> wp.int64: ...


@wp.func
def raster_tile_box(m: Any, e: Any, width: int, height: int) -> wp.vec4i:
    # pixels whose centre (i + 0.5) lies in [m - e, m + e], clamped to the image, as tile indices;
    # an empty box has x0 > x1 or y0 > y1. Clamping in float first keeps huge extents finite.
    lo_x = wp.max(m[0] - e[0] - type(m[0])(0.5), type(m[0])(-1.0))
    hi_x = wp.min(m[0] + e[0] - type(m[0])(0.5), type(m[0])(width))
    lo_y = wp.max(m[1] - e[1] - type(m[0])(0.5), type(m[0])(-1.0))
    hi_y = wp.min(m[1] + e[1] - type(m[0])(0.5), type(m[0])(height))
    x0 = wp.max(int(wp.ceil(lo_x)), 0)
    x1 = wp.min(int(wp.floor(hi_x)), width - 1)
    y0 = wp.max(int(wp.ceil(lo_y)), 0)
    y1 = wp.min(int(wp.floor(hi_y)), height - 1)
    if x0 > x1 or y0 > y1:
        return wp.vec4i(1, 0, 1, 0)
    return wp.vec4i(x0 // TILE, x1 // TILE, y0 // TILE, y1 // TILE)


@wp.func
def raster_row_span(m: Any, c: Any, level: Any, ty: int, height: int):
    """The x range ``(xa, xb)`` of pixel centres p whose row lies in tile row ``ty`` (its centres' y range) and
    with ``0.5 d^T c d <= level`` (d = m - p): the projection onto x of the ellipse cut by the row's strip, one
    interval because both are convex. ``xa > xb`` when the strip misses the ellipse; the whole line when the conic
    is not positive definite in this precision (no tile dropped).

    At a fixed offset dy the ellipse spans dx in ``(-b dy -/+ sqrt(2 a L - det dy^2)) / a`` (conic (a, b, c),
    det = a c - b^2, L = level). The upper end is concave in dy with its maximum at ``dy = -b sqrt(2 L / (det c))``,
    the lower end convex with its minimum at the opposite dy, so each end over the strip is at that dy clamped to
    the strip (itself clamped to the ellipse's dy range |dy| <= sqrt(2 a L / det))."""
    big = type(level)(1.0e30)
    a = c[0]
    b = c[1]
    cc = c[2]
    det = a * cc - b * b
    if not (det > type(level)(0.0) and a > type(level)(0.0) and cc > type(level)(0.0)):
        return wp.vector(-big, big)
    two_l = type(level)(2.0) * level
    reach = wp.sqrt(two_l * a / det)
    lo = wp.max(m[1] - (type(level)(wp.min(ty * TILE + TILE, height) - 1) + type(level)(0.5)), -reach)
    hi = wp.min(m[1] - (type(level)(ty * TILE) + type(level)(0.5)), reach)
    if lo > hi:
        return wp.vector(big, -big)
    k = wp.sqrt(two_l / (det * cc))
    up = wp.clamp(-b * k, lo, hi)
    down = wp.clamp(b * k, lo, hi)
    dx_max = (-b * up + wp.sqrt(wp.max(two_l * a - det * up * up, type(level)(0.0)))) / a
    dx_min = (-b * down - wp.sqrt(wp.max(two_l * a - det * down * down, type(level)(0.0)))) / a
    return wp.vector(m[0] - dx_max, m[0] - dx_min)


@wp.func
def raster_span_reaches(span: Any, tx: int, width: int) -> bool:
    """Whether tile column ``tx``'s pixel centres' x range meets the row's span (raster_row_span)."""
    x0 = type(span[0])(tx * TILE) + type(span[0])(0.5)
    x1 = type(span[0])(wp.min(tx * TILE + TILE, width) - 1) + type(span[0])(0.5)
    return span[0] <= x1 and span[1] >= x0


@wp.func
def raster_binning_level(o: Any):
    """The compositing cut-off of opacity ``o`` as a level of ``0.5 d^T conic d``, with the margin."""
    return raster_cutoff_level(o) * (type(o)(1.0) + type(o)(LEVEL_MARGIN)) + type(o)(LEVEL_MARGIN)


@wp.kernel
def raster_bin_count(
    grid: RasterGrid,
    splats: Any,
    extents: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    image_view: wp.array(dtype=int),
    image_range: wp.array(dtype=wp.vec2i),
    # outputs
    counts: wp.array(dtype=int),
):
    """counts[image * N + n] = tiles reached by Gaussian n in image (0 when culled or outside its range)."""
    tid = wp.tid()
    img, n = raster_pair_index(tid, grid.n_gaussians)
    r = image_range[img]
    if n < r[0] or n >= r[1]:
        return
    pair = image_view[img] * grid.n_gaussians + n
    e = extents[pair]
    if e[0] <= type(e[0])(0.0):
        return
    m = splats.means2d[pair]
    b = raster_tile_box(m, e, grid.width, grid.height)
    c = splats.conics[pair]
    level = raster_binning_level(opacities[n])
    count = int(0)
    for ty in range(b[2], b[3] + 1):
        span = raster_row_span(m, c, level, ty, grid.height)
        for tx in range(b[0], b[1] + 1):
            if grid.ellipse_test == 0 or raster_span_reaches(span, tx, grid.width):
                count += 1
    counts[tid] = count


@wp.func
def raster_past_end_key(grid: RasterGrid) -> wp.int64:
    """The key of slot ``n_images << tile_bits``, one past every tile: it sorts after all real keys (the sort keeps
    ``bit_length(n_images + 1)`` image bits) and raster_bin_ranges gives it no run."""
    return wp.int64(grid.n_images) << wp.int64(grid.tile_bits + 32)


@wp.kernel
def raster_bin_emit(
    grid: RasterGrid,
    splats: Any,
    extents: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    image_view: wp.array(dtype=int),
    counts: wp.array(dtype=int),
    offsets: wp.array(dtype=int),
    # outputs
    keys: wp.array(dtype=wp.int64),
    pair_ids: wp.array(dtype=int),
):
    """Write each (image, Gaussian)'s ``counts`` keys and pair ids from ``offsets`` on; slots the tile loop leaves
    empty get the past-the-end key (``raster_past_end_key``)."""
    tid = wp.tid()
    if counts[tid] == 0:
        return
    img, n = raster_pair_index(tid, grid.n_gaussians)
    pair = image_view[img] * grid.n_gaussians + n
    m = splats.means2d[pair]
    b = raster_tile_box(m, extents[pair], grid.width, grid.height)
    c = splats.conics[pair]
    level = raster_binning_level(opacities[n])
    dbits = raster_float_bits(wp.float32(splats.depths[pair]))
    head = wp.int64(img) << wp.int64(grid.tile_bits + 32)
    j = offsets[tid]
    # This pair's slots end at `end`. The tests below repeat raster_bin_count's and fill them exactly, but the two
    # kernels are compiled apart (CUDA may contract the same float expression differently in each): the bound keeps
    # a disagreement from writing into the next pair's slots, and the fill after the loop keeps a slot the loop
    # left short from holding an uninitialised key (a garbage slot index for raster_bin_ranges to write through).
    end = j + counts[tid]
    for ty in range(b[2], b[3] + 1):
        span = raster_row_span(m, c, level, ty, grid.height)
        for tx in range(b[0], b[1] + 1):
            if grid.ellipse_test != 0 and not raster_span_reaches(span, tx, grid.width):
                continue
            if j == end:
                return
            keys[j] = head | (wp.int64(ty * grid.tiles_x + tx) << wp.int64(32)) | dbits
            pair_ids[j] = pair
            j += 1
    while j < end:
        keys[j] = raster_past_end_key(grid)
        pair_ids[j] = pair
        j += 1


@wp.func
def raster_key_slot(key: wp.int64, n_slots: int) -> int:
    """The (image, tile) slot of a sorted key, or -1 when it lies outside ``[0, n_slots)``."""
    slot = key >> wp.int64(32)
    if slot < wp.int64(0) or slot >= wp.int64(n_slots):
        return -1
    return int(slot)


@wp.kernel
def raster_bin_ranges(
    keys: wp.array(dtype=wp.int64),
    n_isect: int,
    # outputs
    tile_start: wp.array(dtype=int),
    tile_end: wp.array(dtype=int),
):
    """Start/end of each (image, tile)'s run in the sorted keys; slots are ``image << tile_bits | tile``. A key
    outside the slot arrays (the past-the-end key of raster_bin_emit) gets no run, and nothing is written for it."""
    j = wp.tid()
    n_slots = tile_start.shape[0]
    cur = raster_key_slot(keys[j], n_slots)
    if j == 0:
        if cur >= 0:
            tile_start[cur] = 0
    else:
        prev = raster_key_slot(keys[j - 1], n_slots)
        if prev != cur:
            if prev >= 0:
                tile_end[prev] = j
            if cur >= 0:
                tile_start[cur] = j
    if j == n_isect - 1 and cur >= 0:
        tile_end[cur] = n_isect


_BIN_TYPES = lambda s: {"splats": RasterSplats[s], "extents": wp.array(dtype=vec(2, s)),  # noqa: E731
                        "opacities": wp.array(dtype=s)}
overload_floats(raster_bin_count, _BIN_TYPES)
overload_floats(raster_bin_emit, _BIN_TYPES)


# ---------------------------------------------------------------------------------------------------------
# Parameter packs and launchers (one per kernel: ``<kernel>_launch``)
# ---------------------------------------------------------------------------------------------------------
def bit_length(count: int) -> int:
    """Bits needed to store indices ``0 .. count - 1`` (at least 1)."""
    return max(1, (count - 1).bit_length())


def raster_grid(*, n_images: int, n_gaussians: int, width: int, height: int,
                ellipse_test: bool = True) -> RasterGrid:
    """``RasterGrid`` of ``n_images`` images of ``width x height`` px over ``n_gaussians`` Gaussians;
    ``ellipse_test=False`` bins every tile of each extent box (compositing ignores the flag)."""
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    return fill_struct(RasterGrid, n_images=int(n_images), n_gaussians=int(n_gaussians), width=int(width),
                       height=int(height), tiles_x=tiles_x, tiles_per_image=tiles_x * tiles_y,
                       tile_bits=bit_length(tiles_x * tiles_y), ellipse_test=int(bool(ellipse_test)))


def raster_tiles(grid: RasterGrid, tile_start: wp.array, tile_end: wp.array, pair_ids: wp.array) -> RasterTiles:
    """``RasterTiles`` of a grid and its sorted intersections."""
    return fill_struct(RasterTiles, grid=grid, tile_start=tile_start, tile_end=tile_end, pair_ids=pair_ids)


def raster_bin_count_launch(grid: RasterGrid, splats, extents: wp.array, opacities: wp.array, image_view: wp.array,
                            image_range: wp.array, counts: wp.array) -> None:
    """Tiles reached per (image, Gaussian) into zero-initialised ``counts [I*N]`` (``splats`` with conics)."""
    if counts.shape[0]:
        wp.launch(raster_bin_count, dim=counts.shape[0],
                  inputs=[grid, splats, extents, opacities, image_view, image_range],
                  outputs=[counts], device=counts.device)


def raster_bin_emit_launch(grid: RasterGrid, splats, extents: wp.array, opacities: wp.array, image_view: wp.array,
                           counts: wp.array, offsets: wp.array, keys: wp.array, pair_ids: wp.array) -> None:
    """Keys and pair ids of every intersection, at the exclusive-scan ``offsets`` of ``counts``."""
    if counts.shape[0]:
        wp.launch(raster_bin_emit, dim=counts.shape[0],
                  inputs=[grid, splats, extents, opacities, image_view, counts, offsets],
                  outputs=[keys, pair_ids], device=counts.device)


def raster_bin_ranges_launch(keys: wp.array, n_isect: int, tile_start: wp.array, tile_end: wp.array) -> None:
    """Each slot's run in the first ``n_isect`` sorted ``keys``; untouched slots keep their contents."""
    if n_isect:
        wp.launch(raster_bin_ranges, dim=n_isect, inputs=[keys, int(n_isect)], outputs=[tile_start, tile_end],
                  device=keys.device)


def raster_bin_sort(keys: wp.array, pair_ids: wp.array, n_isect: int, *, end_bit: int) -> None:
    """Stable radix sort of the first ``n_isect`` (key, pair id) pairs; both arrays hold ``2 * n_isect``."""
    if n_isect:
        wp.utils.radix_sort_pairs(keys, pair_ids, n_isect, end_bit=end_bit)
