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
  weight[KK-1-j]^T`` (flip offsets, swap channels) on the same ``nbr``, so :func:`conv_input_grad` reuses it;
- weight gradient: ``adj_w[k] = sum_m x[nbr[m, k]] adj_y[m]^T``: per-chunk partial sums over rows, then a
  fixed-order reduction over chunks (deterministic on CUDA, no atomics);
- bias gradient: ``adj_b = sum_m adj_y[m]``.

Two implementations of the forward / input-gradient / weight-gradient GEMMs, equal up to float rounding:

- SIMT (``sparse_conv_fwd``, ``sparse_conv_bwd_weight_partial``): portable scalar loops, any channel count;
- tiled (``tile_fwd_kernel``, ``tile_wgrad_kernel``): a block owns ``tm`` output rows (or one weight-gradient
  chunk), gathers ``[tm, ck]`` input tiles through ``nbr_t[k]`` with ``wp.tile_load_indexed`` (index -1 reads
  zero) and accumulates ``wp.tile_matmul`` into a ``[tm, C_out]`` tile (cuBLASDx on CUDA, scalar GEMM on CPU,
  where it still runs ~3-5x faster than the SIMT loops). Needs channel counts divisible by 8.

Pooling (duplicate rule of the op): queries sharing a voxel are mean-pooled into it (:func:`segment_reduce`)
and voxel outputs are gathered back to the queries (:func:`gather_rows`); each is the other's adjoint.
"""

from __future__ import annotations

import functools
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

FLOAT_TYPES = (wp.float32, wp.float64)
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


@wp.kernel
def sparse_conv_segment_reduce(
    x: wp.array2d(dtype=Any),
    sorted_rows: wp.array(dtype=wp.int32),
    segment_start: wp.array(dtype=wp.int32),
    mean: int,
    out: wp.array2d(dtype=Any),
):
    """out[v, c] = sum (or mean) of x[sorted_rows[i], c] over i in [segment_start[v], segment_start[v+1])."""
    v, c = wp.tid()
    start = segment_start[v]
    end = segment_start[v + 1]
    acc = out.dtype(0.0)
    for i in range(start, end):
        acc += x[sorted_rows[i], c]
    if mean != 0 and end > start:
        acc = acc / out.dtype(end - start)
    out[v, c] = acc


@wp.kernel
def sparse_conv_gather(
    x: wp.array2d(dtype=Any),
    row_to_segment: wp.array(dtype=wp.int32),
    segment_start: wp.array(dtype=wp.int32),
    mean: int,
    out: wp.array2d(dtype=Any),
):
    """out[q, c] = x[v, c] (divided by the size of segment v when ``mean``), v = row_to_segment[q]."""
    q, c = wp.tid()
    v = row_to_segment[q]
    val = x[v, c]
    if mean != 0:
        val = val / out.dtype(segment_start[v + 1] - segment_start[v])
    out[q, c] = val


# ---------------------------------------------------------------------------------------------------------
# Tiled implicit GEMM (CUDA: cuBLASDx tile_matmul; CPU: the same code with block_dim 1)
# ---------------------------------------------------------------------------------------------------------
# Tile shapes are compile-time constants, so these kernels are made per (tile sizes, channels, dtype) by a
# factory. Each gets module="unique" so that a new channel count compiles one small module instead of
# re-hashing (and recompiling) this file's module.
@functools.lru_cache(maxsize=None)
def tile_fwd_kernel(tm: int, ck: int, c_in: int, c_out: int, dtype):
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
def tile_wgrad_kernel(tm: int, ck: int, chunk_rows: int, c_out: int, dtype):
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


def conv_forward_tiled(x: wp.array, nbr_t: wp.array, weight: wp.array, bias2d: wp.array, y: wp.array) -> None:
    """Tiled version of :func:`conv_forward`; ``nbr_t [KK, M]`` = nbr transposed, ``bias2d [1, C_out]``."""
    m, c_in, c_out = x.shape[0], x.shape[1], y.shape[1]
    if m == 0 or c_out == 0:
        return
    tm, ck = tile_shape(c_in, x.dtype)
    kernel = tile_fwd_kernel(tm, ck, c_in, c_out, x.dtype)
    wp.launch_tiled(kernel, dim=[(m + tm - 1) // tm], inputs=[x, nbr_t, weight, bias2d], outputs=[y],
                    block_dim=_block_dim(x.device), device=x.device)


def conv_weight_grad_tiled(x: wp.array, adj_y: wp.array, nbr_t: wp.array, adj_weight: wp.array) -> None:
    """Tiled version of :func:`conv_weight_grad` (same fixed-order chunk reduction)."""
    kk, c_in, c_out = adj_weight.shape
    m = nbr_t.shape[1]
    if m == 0:
        adj_weight.zero_()
        return
    tm, ck = tile_shape(c_in, x.dtype)
    chunks = (m + _WEIGHT_CHUNK_ROWS - 1) // _WEIGHT_CHUNK_ROWS
    partial = wp.empty((chunks, kk, c_in, c_out), dtype=x.dtype, device=x.device)
    kernel = tile_wgrad_kernel(tm, ck, _WEIGHT_CHUNK_ROWS, c_out, x.dtype)
    wp.launch_tiled(kernel, dim=[chunks, kk, c_in // ck], inputs=[x, adj_y, nbr_t], outputs=[partial],
                    block_dim=_block_dim(x.device), device=x.device)
    wp.launch(sparse_conv_bwd_weight_reduce, dim=adj_weight.shape, inputs=[partial], outputs=[adj_weight],
              device=x.device)


def _register_overloads() -> None:
    for t in FLOAT_TYPES:
        a1, a2, a3, a4 = (wp.array(dtype=t), wp.array2d(dtype=t), wp.array3d(dtype=t), wp.array4d(dtype=t))
        wp.overload(sparse_conv_fwd, {"x": a2, "weight": a3, "bias": a1, "y": a2})
        wp.overload(sparse_conv_bwd_weight_partial, {"x": a2, "adj_y": a2, "partial": a4})
        wp.overload(sparse_conv_bwd_weight_reduce, {"partial": a4, "adj_weight": a3})
        wp.overload(sparse_conv_bwd_bias, {"adj_y": a2, "adj_bias": a1})
        wp.overload(sparse_conv_segment_reduce, {"x": a2, "out": a2})
        wp.overload(sparse_conv_gather, {"x": a2, "out": a2})


_register_overloads()


# ---------------------------------------------------------------------------------------------------------
# Launchers: caller allocates outputs (any contents) on the inputs' device; all arrays contiguous.
# ---------------------------------------------------------------------------------------------------------
def conv_forward(x: wp.array, nbr: wp.array, weight: wp.array, bias: wp.array | None, y: wp.array) -> None:
    """y [M, C_out] = submanifold conv of x [M, C_in] with weight [KK, C_in, C_out] and optional bias [C_out]."""
    if bias is None:
        bias = wp.zeros(1, dtype=x.dtype, device=x.device)
        has_bias = 0
    else:
        has_bias = 1
    if y.shape[0] and y.shape[1]:
        wp.launch(sparse_conv_fwd, dim=y.shape, inputs=[x, nbr, weight, bias, has_bias], outputs=[y], device=x.device)


def conv_input_grad(adj_y: wp.array, nbr: wp.array, weight_t: wp.array, adj_x: wp.array) -> None:
    """adj_x [M, C_in] from adj_y [M, C_out]; ``weight_t[j] = weight[KK-1-j]^T`` ([KK, C_out, C_in])."""
    conv_forward(adj_y, nbr, weight_t, None, adj_x)


def conv_weight_grad(x: wp.array, adj_y: wp.array, nbr: wp.array, adj_weight: wp.array) -> None:
    """adj_weight [KK, C_in, C_out] = sum_m x[nbr[m, k]] adj_y[m]^T (deterministic chunked reduction)."""
    m = nbr.shape[0]
    kk, c_in, c_out = adj_weight.shape
    if m == 0:
        adj_weight.zero_()
        return
    chunks = (m + _WEIGHT_CHUNK_ROWS - 1) // _WEIGHT_CHUNK_ROWS
    partial = wp.empty((chunks, kk, c_in, c_out), dtype=x.dtype, device=x.device)
    wp.launch(sparse_conv_bwd_weight_partial, dim=partial.shape, inputs=[x, adj_y, nbr, _WEIGHT_CHUNK_ROWS],
              outputs=[partial], device=x.device)
    wp.launch(sparse_conv_bwd_weight_reduce, dim=adj_weight.shape, inputs=[partial], outputs=[adj_weight],
              device=x.device)


def conv_bias_grad(adj_y: wp.array, adj_bias: wp.array) -> None:
    """adj_bias [C_out] = column sums of adj_y [M, C_out]."""
    wp.launch(sparse_conv_bwd_bias, dim=adj_bias.shape[0], inputs=[adj_y], outputs=[adj_bias], device=adj_y.device)


def segment_reduce(x: wp.array, sorted_rows: wp.array, segment_start: wp.array, out: wp.array, *, mean: bool) -> None:
    """out [S, C] = per-segment sum or mean of rows of x [R, C] (CSR ``segment_start`` [S+1] over ``sorted_rows``)."""
    if out.shape[0] and out.shape[1]:
        wp.launch(sparse_conv_segment_reduce, dim=out.shape, inputs=[x, sorted_rows, segment_start, int(mean)],
                  outputs=[out], device=x.device)


def gather_rows(x: wp.array, row_to_segment: wp.array, segment_start: wp.array, out: wp.array, *, mean: bool) -> None:
    """out [R, C] = x[row_to_segment] (divided by the segment size when ``mean``); adjoint of segment_reduce."""
    if out.shape[0] and out.shape[1]:
        wp.launch(sparse_conv_gather, dim=out.shape, inputs=[x, row_to_segment, segment_start, int(mean)],
                  outputs=[out], device=x.device)
