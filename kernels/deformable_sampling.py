"""Multi-view deformable sampling: a fused weighted bilinear read of V views x L levels x P key points.

Pure Warp (never imports torch); the autograd wrapper is ``focusgs_warp.ops.deformable_sampling``, the torch twin
``focusgs_warp.model.deformable_attention.sample_multiview``. GaussianFormer's ``DeformableAggregationFunction``,
with the semantics of that twin:

    out[q, c] = sum_v sum_l sum_p weights[q, v, l, p, g(c)] * bilinear_l(v, c, uvn[v, q, p]),  g(c) = c // (C // G)

``bilinear_l`` is ``F.grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False)`` of level ``l`` at
``grid = clamp(2 uvn - 1, -2, 2)``: source pixel ``((grid + 1) size - 1) / 2`` (= ``uvn * size - 0.5``, pixel centres
at +0.5), corners outside the map read 0. A weight that is exactly 0 is skipped (no read) and its own gradient is
0. A coordinate with ``|grid| > 2`` (or NaN) reads nothing: every corner there is zero padding, and the clamp's
gradient is 0 there, so skipping it equals the twin's value and gradient.

All levels go in one launch. Layout (the op builds it): the L maps of ``[V, C, H_l, W_l]`` are stored
channels-last, one after another, as ``feats [V, S, C]`` with ``S = sum_l H_l W_l``; level ``l`` starts at pixel row
``levels.start[l]`` and its pixel ``(x, y)`` is row ``start + y W_l + x``. Channels-last makes the 32 threads of a
CUDA warp (32 consecutive channels of one query) read one 128-byte line per corner. ``uvn [V, Q, P]`` of vec2 and
``weights [Q, V, L * P, G]`` (the op's ``[Q, V, L, P, G]`` with L and P merged: Warp arrays have at most 4 axes).

Threads:
- forward and the feature gradient on CUDA: one per ``(q, c)``. Q C is 1-8 M threads (Q 15k-60k, C 64-128),
  enough to fill a GPU many times over; the weight, the key point and the ``w != 0`` branch are the same for a
  warp's threads (one query, and with C / G >= 32 one group), the feature reads / atomic adds are coalesced, and
  each output is written by one thread (no atomics in the forward). One thread per ``(q, g)`` would be 4x-32x
  fewer threads (60k-240k, under one wave of an H100's 270k resident) each walking its C / G channels serially,
  with uncoalesced reads. The feature gradient scatters ``w * corner weight * adj_out`` with float atomics (four
  per read), so its summation order, and float rounding, varies run to run on CUDA.
- the same two on the CPU (``*_rows``): one thread per query. A CPU runs a Warp launch on one core, thread after
  thread, so what counts there is work per element, not parallelism: finding a point's corners once for all C
  channels instead of once per channel made the forward ~3x faster at the tiny preset's sizes (35 -> 12 ms on
  one core, torch's grid_sample path 11 ms). Same values up to float rounding (a different summation order).
- the weight and coordinate gradients: one per ``(q, v, p)`` (Q V P = 0.8-5 M threads) on every device. Each owns
  the ``L x G`` weights of one key point and its coordinate, so it forms the per-group dots over C / G channels
  and the coordinate gradient summed over levels and groups in registers and writes each once: no atomics, and
  no cross-thread reduction over the channels of a group.

The coordinate gradient is grid_sample's (the derivative of the same corner weights, out-of-image corners 0) times
d(pixel)/d(uvn) = size (twice through grid = 2 uvn - 1 times size / 2).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from focusgs_warp.kernels.generic import fill_struct, overload_floats, vec

wp.set_module_options({"enable_backward": False})

MAX_LEVELS = 8
"""Feature levels one launch takes (GaussianFormer uses 4, this project 1-2)."""

_LevelInts = wp.types.vector(length=MAX_LEVELS, dtype=wp.int32)


@wp.struct
class DeformableLevels:
    """Where each level lies in the channels-last buffer ``feats [V, S, C]``: ``count`` levels (<= MAX_LEVELS)."""

    count: wp.int32
    height: _LevelInts
    width: _LevelInts
    start: _LevelInts  # first pixel row of the level in S


@wp.func
def deformable_source(u: Any, size: int):
    """(source pixel coordinate, read?) of unit coordinate ``u`` along an axis of ``size`` pixels.

    grid_sample's unnormalisation of ``grid = 2 u - 1`` with align_corners=False; ``read`` is False where the
    torch twin's clamp to [-2, 2] bites (only zero padding there) or ``u`` is NaN, and the pixel is then 0.
    """
    one = type(u)(1.0)
    two = type(u)(2.0)
    g = two * u - one
    if g >= -two and g <= two:
        return ((g + one) * type(u)(size) - one) / two, True
    return type(u)(0.0), False


@wp.func
def deformable_corners(uv: Any, height: int, width: int):
    """(x0, y0, ax, ay, bx, by, read) of unit point ``uv`` in a ``height x width`` map.

    ``(x0, y0)`` is the top-left corner pixel of the source pixel ``(ix, iy)``, ``ax = ix - x0``, ``bx = x0 + 1 - ix``
    (so the corner weights are grid_sample's ``bx by``, ``ax by``, ``bx ay``, ``ax ay``); ``read`` is False where
    nothing is read (see :func:`deformable_source`), and the rest is then a harmless (0, 0) corner.
    """
    ix, read_x = deformable_source(uv[0], width)
    iy, read_y = deformable_source(uv[1], height)
    fx = wp.floor(ix)
    fy = wp.floor(iy)
    one = type(ix)(1.0)
    return int(fx), int(fy), ix - fx, iy - fy, fx + one - ix, fy + one - iy, read_x and read_y


@wp.func
def deformable_read(feats: wp.array3d(dtype=Any), v: int, start: int, height: int, width: int, x: int, y: int,
                    c: int):
    """feats at pixel (x, y) of the level starting at row ``start``; 0 outside the map (padding_mode zeros)."""
    if x >= 0 and x < width and y >= 0 and y < height:
        return feats[v, start + y * width + x, c]
    return feats.dtype(0.0)


@wp.func
def deformable_bilinear(feats: wp.array3d(dtype=Any), v: int, start: int, height: int, width: int, x0: int, y0: int,
                        ax: Any, ay: Any, bx: Any, by: Any, c: int):
    """grid_sample's bilinear value of channel c from the corners at (x0, y0) with the given corner weights."""
    s = bx * by * deformable_read(feats, v, start, height, width, x0, y0, c)
    s += ax * by * deformable_read(feats, v, start, height, width, x0 + 1, y0, c)
    s += bx * ay * deformable_read(feats, v, start, height, width, x0, y0 + 1, c)
    s += ax * ay * deformable_read(feats, v, start, height, width, x0 + 1, y0 + 1, c)
    return s


@wp.func
def deformable_scatter(adj_feats: wp.array3d(dtype=Any), v: int, start: int, height: int, width: int, x: int,
                       y: int, c: int, value: Any):
    """adj_feats at pixel (x, y) += value, nothing outside the map."""
    if x >= 0 and x < width and y >= 0 and y < height:
        wp.atomic_add(adj_feats, v, start + y * width + x, c, value)


@wp.func
def deformable_scatter_corners(adj_feats: wp.array3d(dtype=Any), v: int, start: int, height: int, width: int,
                               x0: int, y0: int, ax: Any, ay: Any, bx: Any, by: Any, c: int, a: Any):
    """The transpose of :func:`deformable_bilinear`: ``a`` times each corner weight added to its corner."""
    deformable_scatter(adj_feats, v, start, height, width, x0, y0, c, a * bx * by)
    deformable_scatter(adj_feats, v, start, height, width, x0 + 1, y0, c, a * ax * by)
    deformable_scatter(adj_feats, v, start, height, width, x0, y0 + 1, c, a * bx * ay)
    deformable_scatter(adj_feats, v, start, height, width, x0 + 1, y0 + 1, c, a * ax * ay)


@wp.kernel
def deformable_sample_fwd(
    feats: wp.array3d(dtype=Any),
    uvn: wp.array3d(dtype=Any),
    weights: wp.array4d(dtype=Any),
    levels: DeformableLevels,
    # outputs
    out: wp.array2d(dtype=Any),
):
    """out[q, c] = sum over (v, l, p) with a non-zero weight of weight * bilinear value; thread (q, c) (GPU)."""
    q, c = wp.tid()
    n_points = uvn.shape[2]
    g = c // (feats.shape[2] // weights.shape[3])
    zero = out.dtype(0.0)
    acc = zero
    for v in range(uvn.shape[0]):
        for l in range(levels.count):
            h = levels.height[l]
            w = levels.width[l]
            start = levels.start[l]
            for p in range(n_points):
                wt = weights[q, v, l * n_points + p, g]
                if wt != zero:
                    x0, y0, ax, ay, bx, by, read = deformable_corners(uvn[v, q, p], h, w)
                    if read:
                        acc += wt * deformable_bilinear(feats, v, start, h, w, x0, y0, ax, ay, bx, by, c)
    out[q, c] = acc


@wp.kernel
def deformable_sample_fwd_rows(
    feats: wp.array3d(dtype=Any),
    uvn: wp.array3d(dtype=Any),
    weights: wp.array4d(dtype=Any),
    levels: DeformableLevels,
    # outputs
    out: wp.array2d(dtype=Any),
):
    """:func:`deformable_sample_fwd` with one thread per query row q (CPU): corners found once per point."""
    q = wp.tid()
    n_points = uvn.shape[2]
    n_groups = weights.shape[3]
    per_group = feats.shape[2] // n_groups
    zero = out.dtype(0.0)
    for c in range(feats.shape[2]):
        out[q, c] = zero
    for v in range(uvn.shape[0]):
        for l in range(levels.count):
            h = levels.height[l]
            w = levels.width[l]
            start = levels.start[l]
            for p in range(n_points):
                x0, y0, ax, ay, bx, by, read = deformable_corners(uvn[v, q, p], h, w)
                for g in range(n_groups):
                    wt = weights[q, v, l * n_points + p, g]
                    if wt != zero and read:
                        for c in range(g * per_group, (g + 1) * per_group):
                            s = deformable_bilinear(feats, v, start, h, w, x0, y0, ax, ay, bx, by, c)
                            out[q, c] = out[q, c] + wt * s


@wp.kernel
def deformable_sample_bwd_features(
    uvn: wp.array3d(dtype=Any),
    weights: wp.array4d(dtype=Any),
    levels: DeformableLevels,
    adj_out: wp.array2d(dtype=Any),
    # outputs (zeroed by the caller, accumulated)
    adj_feats: wp.array3d(dtype=Any),
):
    """adj_feats[v, pixel, c] += weight * corner weight * adj_out[q, c] for every read; thread (q, c) (GPU)."""
    q, c = wp.tid()
    zero = adj_out.dtype(0.0)
    go = adj_out[q, c]
    if go == zero:
        return
    n_points = uvn.shape[2]
    g = c // (adj_feats.shape[2] // weights.shape[3])
    for v in range(uvn.shape[0]):
        for l in range(levels.count):
            h = levels.height[l]
            w = levels.width[l]
            start = levels.start[l]
            for p in range(n_points):
                wt = weights[q, v, l * n_points + p, g]
                if wt != zero:
                    x0, y0, ax, ay, bx, by, read = deformable_corners(uvn[v, q, p], h, w)
                    if read:
                        deformable_scatter_corners(adj_feats, v, start, h, w, x0, y0, ax, ay, bx, by, c, wt * go)


@wp.kernel
def deformable_sample_bwd_features_rows(
    uvn: wp.array3d(dtype=Any),
    weights: wp.array4d(dtype=Any),
    levels: DeformableLevels,
    adj_out: wp.array2d(dtype=Any),
    # outputs (zeroed by the caller, accumulated)
    adj_feats: wp.array3d(dtype=Any),
):
    """:func:`deformable_sample_bwd_features` with one thread per query row q (CPU)."""
    q = wp.tid()
    n_points = uvn.shape[2]
    n_groups = weights.shape[3]
    per_group = adj_feats.shape[2] // n_groups
    zero = adj_out.dtype(0.0)
    for v in range(uvn.shape[0]):
        for l in range(levels.count):
            h = levels.height[l]
            w = levels.width[l]
            start = levels.start[l]
            for p in range(n_points):
                x0, y0, ax, ay, bx, by, read = deformable_corners(uvn[v, q, p], h, w)
                for g in range(n_groups):
                    wt = weights[q, v, l * n_points + p, g]
                    if wt != zero and read:
                        for c in range(g * per_group, (g + 1) * per_group):
                            deformable_scatter_corners(adj_feats, v, start, h, w, x0, y0, ax, ay, bx, by, c,
                                                       wt * adj_out[q, c])


@wp.kernel
def deformable_sample_bwd_points(
    feats: wp.array3d(dtype=Any),
    uvn: wp.array3d(dtype=Any),
    weights: wp.array4d(dtype=Any),
    levels: DeformableLevels,
    adj_out: wp.array2d(dtype=Any),
    # outputs
    adj_weights: wp.array4d(dtype=Any),
    adj_uvn: wp.array3d(dtype=Any),
):
    """Gradients of one key point's weights and coordinate; thread (q, v, p) (every device).

    adj_weights[q, v, l P + p, g] = sum over the group's channels of adj_out[q, c] * bilinear value (0 for a zero
    weight); adj_uvn[v, q, p] = sum over (l, g, c) of weight * adj_out[q, c] * d bilinear / d uvn.
    """
    q, v, p = wp.tid()
    zero = adj_out.dtype(0.0)
    n_points = uvn.shape[2]
    n_groups = weights.shape[3]
    per_group = feats.shape[2] // n_groups
    uv = uvn[v, q, p]
    adj_u = zero
    adj_v = zero
    for l in range(levels.count):
        h = levels.height[l]
        w = levels.width[l]
        start = levels.start[l]
        x0, y0, ax, ay, bx, by, read = deformable_corners(uv, h, w)
        gx = zero  # d out / d (source pixel x), weighted and summed over this level's groups and channels
        gy = zero
        for g in range(n_groups):
            wt = weights[q, v, l * n_points + p, g]
            dot = zero
            if wt != zero and read:
                dx = zero
                dy = zero
                for c in range(g * per_group, (g + 1) * per_group):
                    go = adj_out[q, c]
                    f00 = deformable_read(feats, v, start, h, w, x0, y0, c)
                    f10 = deformable_read(feats, v, start, h, w, x0 + 1, y0, c)
                    f01 = deformable_read(feats, v, start, h, w, x0, y0 + 1, c)
                    f11 = deformable_read(feats, v, start, h, w, x0 + 1, y0 + 1, c)
                    dot += go * (bx * by * f00 + ax * by * f10 + bx * ay * f01 + ax * ay * f11)
                    dx += go * (by * (f10 - f00) + ay * (f11 - f01))
                    dy += go * (bx * (f01 - f00) + ax * (f11 - f10))
                gx += wt * dx
                gy += wt * dy
            adj_weights[q, v, l * n_points + p, g] = dot
        adj_u += gx * adj_out.dtype(w)  # d(source pixel x) / d u = W
        adj_v += gy * adj_out.dtype(h)
    adj_uvn[v, q, p] = wp.vector(adj_u, adj_v)


def _a(s, ndim: int = 1):
    return wp.array(dtype=s, ndim=ndim)


for _fwd in (deformable_sample_fwd, deformable_sample_fwd_rows):
    overload_floats(_fwd, lambda s: {"feats": _a(s, 3), "uvn": _a(vec(2, s), 3), "weights": _a(s, 4), "out": _a(s, 2)})
for _bwd in (deformable_sample_bwd_features, deformable_sample_bwd_features_rows):
    overload_floats(_bwd, lambda s: {"uvn": _a(vec(2, s), 3), "weights": _a(s, 4), "adj_out": _a(s, 2),
                                     "adj_feats": _a(s, 3)})
overload_floats(deformable_sample_bwd_points, lambda s: {
    "feats": _a(s, 3), "uvn": _a(vec(2, s), 3), "weights": _a(s, 4), "adj_out": _a(s, 2),
    "adj_weights": _a(s, 4), "adj_uvn": _a(vec(2, s), 3)})


# ---------------------------------------------------------------------------------------------------------
# Builders and launchers (one per kernel, ``<kernel>_launch``): caller-allocated, contiguous arrays on one device.
# ---------------------------------------------------------------------------------------------------------
def deformable_levels(shapes) -> DeformableLevels:
    """``DeformableLevels`` of the level sizes ``[(H_0, W_0), ...]`` stored one after another (at most MAX_LEVELS)."""
    shapes = [(int(h), int(w)) for h, w in shapes]
    if len(shapes) > MAX_LEVELS:
        raise ValueError(f"levels: at most {MAX_LEVELS} levels per launch, got {len(shapes)}")
    heights, widths, starts = [0] * MAX_LEVELS, [0] * MAX_LEVELS, [0] * MAX_LEVELS
    start = 0
    for i, (h, w) in enumerate(shapes):
        heights[i], widths[i], starts[i] = h, w, start
        start += h * w
    return fill_struct(DeformableLevels, count=len(shapes), height=_LevelInts(*heights), width=_LevelInts(*widths),
                       start=_LevelInts(*starts))


def deformable_sample_fwd_launch(feats: wp.array, uvn: wp.array, weights: wp.array, levels: DeformableLevels,
                                 out: wp.array) -> None:
    """out [Q, C] from ``feats [V, S, C]``, ``uvn [V, Q, P]`` (vec2), ``weights [Q, V, L * P, G]``."""
    if out.shape[0] and out.shape[1]:
        wp.launch(deformable_sample_fwd, dim=out.shape, inputs=[feats, uvn, weights, levels], outputs=[out],
                  device=out.device)


def deformable_sample_fwd_rows_launch(feats: wp.array, uvn: wp.array, weights: wp.array, levels: DeformableLevels,
                                      out: wp.array) -> None:
    """:func:`deformable_sample_fwd_launch` with one thread per query (the CPU's choice)."""
    if out.shape[0] and out.shape[1]:
        wp.launch(deformable_sample_fwd_rows, dim=out.shape[0], inputs=[feats, uvn, weights, levels], outputs=[out],
                  device=out.device)


def deformable_sample_bwd_features_launch(uvn: wp.array, weights: wp.array, levels: DeformableLevels,
                                          adj_out: wp.array, adj_feats: wp.array) -> None:
    """adj_feats [V, S, C] += the feature gradient of ``adj_out [Q, C]`` (the caller zeroes adj_feats first)."""
    if adj_out.shape[0] and adj_out.shape[1]:
        wp.launch(deformable_sample_bwd_features, dim=adj_out.shape, inputs=[uvn, weights, levels, adj_out],
                  outputs=[adj_feats], device=adj_out.device)


def deformable_sample_bwd_features_rows_launch(uvn: wp.array, weights: wp.array, levels: DeformableLevels,
                                               adj_out: wp.array, adj_feats: wp.array) -> None:
    """:func:`deformable_sample_bwd_features_launch` with one thread per query (the CPU's choice)."""
    if adj_out.shape[0] and adj_out.shape[1]:
        wp.launch(deformable_sample_bwd_features_rows, dim=adj_out.shape[0], inputs=[uvn, weights, levels, adj_out],
                  outputs=[adj_feats], device=adj_out.device)


def deformable_sample_bwd_points_launch(feats: wp.array, uvn: wp.array, weights: wp.array, levels: DeformableLevels,
                                        adj_out: wp.array, adj_weights: wp.array, adj_uvn: wp.array) -> None:
    """adj_weights [Q, V, L * P, G] and adj_uvn [V, Q, P] (vec2) of ``adj_out [Q, C]``; both written in full."""
    v, q, p = uvn.shape
    if q and v and p:
        wp.launch(deformable_sample_bwd_points, dim=(q, v, p), inputs=[feats, uvn, weights, levels, adj_out],
                  outputs=[adj_weights, adj_uvn], device=uvn.device)
