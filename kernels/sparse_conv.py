"""Submanifold sparse 3D convolution on a voxel neighbour table: forward, hand-written backward, pooling.

Pure Warp (never imports torch); the autograd wrapper is ``focusgs_warp.ops.sparse_conv``. Every kernel is
generic over float32 / float64 (explicit overloads below) and deterministic: each output element is
written by exactly one thread (or one tile block) that sums in a fixed order: no float atomics anywhere.

Notation: ``M`` voxels, ``KK = K^3`` offsets, ``nbr [M, KK]`` int32 (-1 = missing, offset order of
``focusgs_warp.kernels.sparse_grid``), ``weight [KK, C_in, C_out]``.

- forward: ``y[m] = bias + sum_k weight[k]^T x[nbr[m, k]]`` (output-stationary gather-GEMM, one thread per
  ``(m, c_out)``);
- input gradient: ``adj_x[n] = sum_k weight[k] adj_y[nbr[n, KK-1-k]]``, the transposed map is the mirrored
  offset. Re-indexing ``j = KK-1-k`` turns it into the *forward* kernel with ``weight_t[j] =
  weight[KK-1-j]^T`` (flip offsets, swap channels) on the same ``nbr``, so the op reuses the forward launcher;
- weight gradient: ``adj_w[k] = sum_m x[nbr[m, k]] adj_y[m]^T``: per-chunk partial sums over rows, then a
  fixed-order reduction over chunks (deterministic on CUDA, no atomics);
- bias gradient: ``adj_b = sum_m adj_y[m]``.

Two implementations of the forward / input-gradient / weight-gradient GEMMs, equal up to float rounding:

- SIMT (``sparse_conv_fwd``, ``sparse_conv_bwd_weight_partial``): portable scalar loops, any channel count;
- tiled (``sparse_conv_tile_fwd``, ``sparse_conv_tile_wgrad``): a block owns ``tm`` output rows (or one weight-gradient
  chunk), gathers ``[tm, ck]`` input tiles through ``nbr_t[k]`` with ``wp.tile_load_indexed`` (index -1 reads
  zero) and accumulates ``wp.tile_matmul`` into a ``[tm, C_out]`` tile (cuBLASDx on CUDA, scalar GEMM on CPU,
  where it still runs ~3-5x faster than the SIMT loops). Needs channel counts divisible by 8.

Pooling (duplicate rule of the op): queries sharing a voxel are mean-pooled into it (:func:`sparse_conv_segment_reduce`)
and voxel outputs are gathered back to the queries (:func:`sparse_conv_gather`); each is the other's adjoint.
The index arrays of that pooling travel together as the ``SparsePooling`` struct.

Launchers: one per kernel, ``<kernel>_launch`` (caller-allocated outputs); :func:`sparse_conv_weight_grad` is
the one pipeline (partial sums + reduction). The tiled kernels are the documented exception to module-level
kernels (docs/kernels.md): their tile shapes are compile-time constants, so a cached factory named like the
kernel makes one per (tile sizes, channels, dtype).
"""

from __future__ import annotations

import functools
from typing import Any

import warp as wp

from focusgs_warp.kernels.generic import fill_struct, overload_floats

wp.set_module_options({"enable_backward": False})

_WEIGHT_CHUNK_ROWS = 2048  # rows per partial sum of the weight gradient


@wp.kernel
def sparse_conv_fwd(
    x: wp.array2d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int32),
    weight: wp.array3d(dtype=Any),
    bias: wp.array(dtype=Any),
    has_bias: int,
    y: wp.array2d(dtype=Any),
):
    """y[m, co] = bias[co] + sum_k sum_ci x[nbr[m, k], ci] weight[k, ci, co]; thread (m, co)."""
    m, co = wp.tid()
    acc = y.dtype(0.0)
    if has_bias != 0:
        acc = bias[co]
    c_in = x.shape[1]
    for k in range(nbr.shape[1]):
        n = nbr[m, k]
        if n >= 0:
            for ci in range(c_in):
                acc += x[n, ci] * weight[k, ci, co]
    y[m, co] = acc


@wp.kernel
def sparse_conv_bwd_weight_partial(
    x: wp.array2d(dtype=Any),
    adj_y: wp.array2d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int32),
    chunk_rows: int,
    partial: wp.array4d(dtype=Any),
):
    """partial[s, k, ci, co] = sum over rows m of chunk s of x[nbr[m, k], ci] adj_y[m, co]."""
    s, k, ci, co = wp.tid()
    acc = partial.dtype(0.0)
    start = s * chunk_rows
    end = wp.min(start + chunk_rows, nbr.shape[0])
    for m in range(start, end):
        n = nbr[m, k]
        if n >= 0:
            acc += x[n, ci] * adj_y[m, co]
    partial[s, k, ci, co] = acc


@wp.kernel
def sparse_conv_bwd_weight_reduce(partial: wp.array4d(dtype=Any), adj_weight: wp.array3d(dtype=Any)):
    """adj_weight[k, ci, co] = sum_s partial[s, k, ci, co] in chunk order."""
    k, ci, co = wp.tid()
    acc = adj_weight.dtype(0.0)
    for s in range(partial.shape[0]):
        acc += partial[s, k, ci, co]
    adj_weight[k, ci, co] = acc


@wp.kernel
def sparse_conv_bwd_bias(adj_y: wp.array2d(dtype=Any), adj_bias: wp.array(dtype=Any)):
    """adj_bias[co] = sum_m adj_y[m, co]."""
    co = wp.tid()
    acc = adj_bias.dtype(0.0)
    for m in range(adj_y.shape[0]):
        acc += adj_y[m, co]
    adj_bias[co] = acc


@wp.struct
class SparsePooling:
    """Rows (queries) grouped by segment (voxel): segment ``v`` owns ``sorted_rows[segment_start[v]:segment_start[v+1]]``."""

    sorted_rows: wp.array(dtype=wp.int32)  # [R]
    segment_start: wp.array(dtype=wp.int32)  # [S + 1]
    row_to_segment: wp.array(dtype=wp.int32)  # [R]


@wp.kernel
def sparse_conv_segment_reduce(
    x: wp.array2d(dtype=Any),
    pooling: SparsePooling,
    mean: int,
    out: wp.array2d(dtype=Any),
):
    """out[v, c] = sum (or mean) of x[sorted_rows[i], c] over i in [segment_start[v], segment_start[v+1])."""
    v, c = wp.tid()
    start = pooling.segment_start[v]
    end = pooling.segment_start[v + 1]
    acc = out.dtype(0.0)
    for i in range(start, end):
        acc += x[pooling.sorted_rows[i], c]
    if mean != 0 and end > start:
        acc = acc / out.dtype(end - start)
    out[v, c] = acc


@wp.kernel
def sparse_conv_gather(
    x: wp.array2d(dtype=Any),
    pooling: SparsePooling,
    mean: int,
    out: wp.array2d(dtype=Any),
):
    """out[q, c] = x[v, c] (divided by the size of segment v when ``mean``), v = row_to_segment[q]."""
    q, c = wp.tid()
    v = pooling.row_to_segment[q]
    val = x[v, c]
    if mean != 0:
        val = val / out.dtype(pooling.segment_start[v + 1] - pooling.segment_start[v])
    out[q, c] = val


# ---------------------------------------------------------------------------------------------------------
# Tiled implicit GEMM (CUDA: cuBLASDx tile_matmul; CPU: the same code with block_dim 1)
# ---------------------------------------------------------------------------------------------------------
# Tile shapes are compile-time constants, so these kernels are made per (tile sizes, channels, dtype) by a
# factory. Each gets module="unique" so that a new channel count compiles one small module instead of
# re-hashing (and recompiling) this file's module.
@functools.lru_cache(maxsize=None)
def sparse_conv_tile_fwd(tm: int, ck: int, c_in: int, c_out: int, dtype):
    """y[rows of block i] = bias + sum_k gather(x, nbr_t[k]) @ weight[k], K-chunks of ``ck`` input channels."""
    chunks = c_in // ck

    def body(x: wp.array2d(dtype=dtype), nbr_t: wp.array2d(dtype=wp.int32), weight: wp.array3d(dtype=dtype),
             bias: wp.array2d(dtype=dtype), y: wp.array2d(dtype=dtype)):
        i = wp.tid()
        acc = wp.tile_zeros(shape=(tm, c_out), dtype=dtype)
        for k in range(nbr_t.shape[0]):
            idx = wp.tile_load(nbr_t[k], shape=tm, offset=i * tm)  # rows past M read 0; never stored
            for c in range(chunks):
                a = wp.tile_load_indexed(x, indices=idx, shape=(tm, ck), offset=(0, c * ck), axis=0)  # -1 reads 0
                b = wp.tile_load(weight[k], shape=(ck, c_out), offset=(c * ck, 0))
                wp.tile_matmul(a, b, acc)
        out = acc + wp.tile_broadcast(wp.tile_load(bias, shape=(1, c_out)), shape=(tm, c_out))
        wp.tile_store(y, out, offset=(i * tm, 0))

    body.__name__ = f"sparse_conv_tile_fwd_{tm}_{ck}_{c_in}_{c_out}_{dtype.__name__}"
    return wp.kernel(body, module="unique", module_options={"enable_backward": False})


@functools.lru_cache(maxsize=None)
def sparse_conv_tile_wgrad(tm: int, ck: int, chunk_rows: int, c_out: int, dtype):
    """partial[s, k, c*ck:(c+1)*ck, :] = sum over row tiles of chunk s of gather(x, nbr_t[k])^T @ adj_y."""

    def body(x: wp.array2d(dtype=dtype), adj_y: wp.array2d(dtype=dtype), nbr_t: wp.array2d(dtype=wp.int32),
             partial: wp.array4d(dtype=dtype)):
        s, k, c = wp.tid()
        acc = wp.tile_zeros(shape=(ck, c_out), dtype=dtype)
        m = nbr_t.shape[1]
        start = s * chunk_rows
        end = wp.min(start + chunk_rows, m)
        for r in range(start, end, tm):
            idx = wp.tile_load(nbr_t[k], shape=tm, offset=r)
            a = wp.tile_load_indexed(x, indices=idx, shape=(tm, ck), offset=(0, c * ck), axis=0)
            g = wp.tile_load(adj_y, shape=(tm, c_out), offset=(r, 0))  # rows past M read 0
            wp.tile_matmul(wp.tile_transpose(a), g, acc)
        wp.tile_store(partial[s, k], acc, offset=(c * ck, 0))

    body.__name__ = f"sparse_conv_tile_wgrad_{tm}_{ck}_{chunk_rows}_{c_out}_{dtype.__name__}"
    return wp.kernel(body, module="unique", module_options={"enable_backward": False})


def tile_shape(c_in: int, dtype) -> tuple[int, int] | None:
    """(rows per tile, input-channel chunk) for the tiled path, or None when channels don't suit it."""
    ck_max = 32 if dtype == wp.float32 else 16
    for ck in (32, 16, 8):
        if ck <= ck_max and c_in % ck == 0:
            return (32 if dtype == wp.float32 else 16), ck
    return None


def _block_dim(device) -> int:
    return 128 if wp.get_device(device).is_cuda else 1


def _a(s, ndim: int = 1):
    return wp.array(dtype=s, ndim=ndim)


overload_floats(sparse_conv_fwd, lambda s: {"x": _a(s, 2), "weight": _a(s, 3), "bias": _a(s), "y": _a(s, 2)})
overload_floats(sparse_conv_bwd_weight_partial, lambda s: {"x": _a(s, 2), "adj_y": _a(s, 2), "partial": _a(s, 4)})
overload_floats(sparse_conv_bwd_weight_reduce, lambda s: {"partial": _a(s, 4), "adj_weight": _a(s, 3)})
overload_floats(sparse_conv_bwd_bias, lambda s: {"adj_y": _a(s, 2), "adj_bias": _a(s)})
overload_floats(sparse_conv_segment_reduce, lambda s: {"x": _a(s, 2), "out": _a(s, 2)})
overload_floats(sparse_conv_gather, lambda s: {"x": _a(s, 2), "out": _a(s, 2)})


# ---------------------------------------------------------------------------------------------------------
# Launchers (one per kernel, ``<kernel>_launch``): caller allocates outputs on the inputs' device; contiguous.
# ---------------------------------------------------------------------------------------------------------
def sparse_pooling(sorted_rows: wp.array, segment_start: wp.array, row_to_segment: wp.array) -> SparsePooling:
    """``SparsePooling`` of the CSR grouping of R rows into S segments (int32 arrays)."""
    return fill_struct(SparsePooling, sorted_rows=sorted_rows, segment_start=segment_start,
                       row_to_segment=row_to_segment)


def sparse_conv_fwd_launch(x: wp.array, nbr: wp.array, weight: wp.array, bias: wp.array | None,
                           y: wp.array) -> None:
    """y [M, C_out] = submanifold conv of x [M, C_in] with weight [KK, C_in, C_out] and optional bias [C_out].

    The input gradient is this launch too: ``adj_x`` from ``adj_y`` with ``weight_t[j] = weight[KK-1-j]^T``.
    """
    has_bias = int(bias is not None)
    if bias is None:
        bias = wp.zeros(1, dtype=x.dtype, device=x.device)
    if y.shape[0] and y.shape[1]:
        wp.launch(sparse_conv_fwd, dim=y.shape, inputs=[x, nbr, weight, bias, has_bias], outputs=[y], device=x.device)


def sparse_conv_bwd_weight_partial_launch(x: wp.array, adj_y: wp.array, nbr: wp.array, chunk_rows: int,
                                          partial: wp.array) -> None:
    """partial [S, KK, C_in, C_out]: the weight gradient of each chunk of ``chunk_rows`` rows."""
    wp.launch(sparse_conv_bwd_weight_partial, dim=partial.shape, inputs=[x, adj_y, nbr, int(chunk_rows)],
              outputs=[partial], device=x.device)


def sparse_conv_bwd_weight_reduce_launch(partial: wp.array, adj_weight: wp.array) -> None:
    """adj_weight [KK, C_in, C_out] = sum of ``partial`` over chunks, in chunk order."""
    wp.launch(sparse_conv_bwd_weight_reduce, dim=adj_weight.shape, inputs=[partial], outputs=[adj_weight],
              device=partial.device)


def sparse_conv_bwd_bias_launch(adj_y: wp.array, adj_bias: wp.array) -> None:
    """adj_bias [C_out] = column sums of adj_y [M, C_out]."""
    wp.launch(sparse_conv_bwd_bias, dim=adj_bias.shape[0], inputs=[adj_y], outputs=[adj_bias], device=adj_y.device)


def sparse_conv_segment_reduce_launch(x: wp.array, pooling: SparsePooling, out: wp.array, *, mean: bool) -> None:
    """out [S, C] = per-segment sum or mean of the rows of x [R, C]."""
    if out.shape[0] and out.shape[1]:
        wp.launch(sparse_conv_segment_reduce, dim=out.shape, inputs=[x, pooling, int(mean)], outputs=[out],
                  device=x.device)


def sparse_conv_gather_launch(x: wp.array, pooling: SparsePooling, out: wp.array, *, mean: bool) -> None:
    """out [R, C] = x[row_to_segment] (divided by the segment size when ``mean``); adjoint of segment_reduce."""
    if out.shape[0] and out.shape[1]:
        wp.launch(sparse_conv_gather, dim=out.shape, inputs=[x, pooling, int(mean)], outputs=[out], device=x.device)


def sparse_conv_tile_fwd_launch(x: wp.array, nbr_t: wp.array, weight: wp.array, bias2d: wp.array,
                                y: wp.array) -> None:
    """Tiled :func:`sparse_conv_fwd_launch`; ``nbr_t [KK, M]`` = nbr transposed, ``bias2d [1, C_out]``."""
    m, c_in, c_out = x.shape[0], x.shape[1], y.shape[1]
    if m == 0 or c_out == 0:
        return
    tm, ck = tile_shape(c_in, x.dtype)
    kernel = sparse_conv_tile_fwd(tm, ck, c_in, c_out, x.dtype)
    wp.launch_tiled(kernel, dim=[(m + tm - 1) // tm], inputs=[x, nbr_t, weight, bias2d], outputs=[y],
                    block_dim=_block_dim(x.device), device=x.device)


def sparse_conv_tile_wgrad_launch(x: wp.array, adj_y: wp.array, nbr_t: wp.array, chunk_rows: int,
                                  partial: wp.array) -> None:
    """Tiled :func:`sparse_conv_bwd_weight_partial_launch` (``nbr_t [KK, M]``)."""
    tm, ck = tile_shape(x.shape[1], x.dtype)
    kernel = sparse_conv_tile_wgrad(tm, ck, int(chunk_rows), partial.shape[3], x.dtype)
    wp.launch_tiled(kernel, dim=[partial.shape[0], partial.shape[1], x.shape[1] // ck], inputs=[x, adj_y, nbr_t],
                    outputs=[partial], block_dim=_block_dim(x.device), device=x.device)


def sparse_conv_weight_grad(x: wp.array, adj_y: wp.array, nbr: wp.array, adj_weight: wp.array, *,
                            tiled: bool) -> None:
    """adj_weight [KK, C_in, C_out] = sum_m x[nbr[m, k]] adj_y[m]^T (chunked partial sums, fixed-order reduce).

    ``nbr`` is ``[M, KK]``, or its transpose ``[KK, M]`` when ``tiled``.
    """
    kk, c_in, c_out = adj_weight.shape
    m = nbr.shape[1] if tiled else nbr.shape[0]
    if m == 0:
        adj_weight.zero_()
        return
    chunks = (m + _WEIGHT_CHUNK_ROWS - 1) // _WEIGHT_CHUNK_ROWS
    partial = wp.empty((chunks, kk, c_in, c_out), dtype=x.dtype, device=x.device)
    partial_launch = sparse_conv_tile_wgrad_launch if tiled else sparse_conv_bwd_weight_partial_launch
    partial_launch(x, adj_y, nbr, _WEIGHT_CHUNK_ROWS, partial)
    sparse_conv_bwd_weight_reduce_launch(partial, adj_weight)
