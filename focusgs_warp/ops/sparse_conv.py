"""Submanifold sparse 3D convolution of query points on a voxel hash grid (paper: self-context aggregation).

Pipeline for queries ``positions [Q, 3]`` (world metres) with ``features [Q, C_in]``:

1. :func:`build_voxel_geometry` (once per point set, no grad): voxel ``floor((p - origin) / voxel_size)``
   per axis (computed in float64), distinct voxels sorted by (x, y, z), the point -> voxel map, a CAS hash
   table of packed int64 keys (load factor <= 0.5) and the neighbour table ``nbr [M, K^3]`` per kernel size.
   Every layer and every backward pass reuses it.
2. Duplicate rule: the queries of one voxel are **mean-pooled** into it, the voxels are convolved (output
   only at occupied voxels: submanifold), and each query **receives its voxel's output** (gather back).
3. Conv: ``out[m] = bias + sum_k weight[k]^T x[nbr[m, k]]``.

Weight layout: ``weight [K^3, C_in, C_out]`` with offset index ``k = (dx + r) K^2 + (dy + r) K + (dz + r)``,
``r = K // 2``, ``(dx, dy, dz)`` the neighbour's voxel offset along world x, y, z. This equals a dense
``torch.nn.functional.conv3d`` (cross-correlation, padding K//2) on a grid laid out ``[B, C, X, Y, Z]`` with
``conv3d_weight [C_out, C_in, kx, ky, kz]`` via ``weight = conv3d_weight.permute(2, 3, 4, 1, 0).reshape(K^3,
C_in, C_out)`` (:func:`conv3d_weight_to_sparse`). Voxel coordinates per axis must lie in ``[-2^20, 2^20 - 1]``.
All kernels are deterministic (no float atomics): results are identical run to run on CPU and CUDA.
``algo="auto"`` uses the tiled implicit GEMM (``wp.tile_matmul``) when both channel counts are multiples of 8
and >= 16, else the portable SIMT kernels; both are exact fp32/fp64 (no TF32).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.runtime import init, stream_scope, torch_view, wp_float, wp_view

_FLOATS = (torch.float32, torch.float64)


@dataclass
class VoxelGeometry:
    """Voxelization of Q query points, shared by every sparse conv layer at one voxel size.

    Fields (all on one device): ``coords [M, 3]`` int32 voxel coordinates (x, y, z) sorted by (x, y, z);
    ``point_to_voxel [Q]`` int32; ``counts [M]`` int32 queries per voxel; ``voxel_start [M+1]`` int32 CSR
    offsets into ``sorted_points [Q]`` int32 (query ids grouped by voxel, ascending within a voxel);
    ``table_keys [T]`` int64 / ``table_values [T]`` int32 the hash table (T a power of two >= 2M);
    ``neighbours`` maps kernel size K to ``nbr [M, K^3]`` int32 (-1 = empty) and ``neighbours_t`` to its
    transpose ``[K^3, M]`` (tiled kernels). ``voxel_size`` in metres, ``origin`` (x, y, z) in metres.
    """

    voxel_size: float
    origin: tuple[float, float, float]
    coords: torch.Tensor
    point_to_voxel: torch.Tensor
    counts: torch.Tensor
    voxel_start: torch.Tensor
    sorted_points: torch.Tensor
    table_keys: torch.Tensor
    table_values: torch.Tensor
    neighbours: dict[int, torch.Tensor] = field(default_factory=dict)
    neighbours_t: dict[int, torch.Tensor] = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return self.point_to_voxel.shape[0]

    @property
    def num_voxels(self) -> int:
        return self.coords.shape[0]

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def nbr(self, kernel_size: int) -> torch.Tensor:
        """Neighbour table ``[M, K^3]`` for ``kernel_size`` (built from the hash table on first use, cached)."""
        _check_kernel_size(kernel_size)
        if kernel_size not in self.neighbours:
            import warp as wp

            from focusgs_warp.kernels import sparse_grid as sg

            init()
            with stream_scope(self.device):
                table = sg.sparse_hash_table(wp_view(self.table_keys), wp_view(self.table_values))
                coords = wp_view(self.coords, wp.vec3i)
                nbr = sg.neighbour_table(coords, table, kernel_size=kernel_size)
                self.neighbours[kernel_size] = torch_view(nbr)
        return self.neighbours[kernel_size]

    def nbr_t(self, kernel_size: int) -> torch.Tensor:
        """Transposed neighbour table ``[K^3, M]`` (contiguous rows per offset, for the tiled kernels), cached."""
        if kernel_size not in self.neighbours_t:
            self.neighbours_t[kernel_size] = self.nbr(kernel_size).t().contiguous()
        return self.neighbours_t[kernel_size]


def _check_kernel_size(kernel_size) -> int:
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size: expected an odd int >= 1, got {kernel_size!r}")
    return kernel_size


def _check_origin(origin) -> tuple[float, float, float]:
    if origin is None:
        return (0.0, 0.0, 0.0)
    if isinstance(origin, torch.Tensor):
        origin = origin.detach().cpu().tolist()
    if not isinstance(origin, Sequence) or len(origin) != 3:
        raise ValueError(f"origin: expected 3 numbers (x, y, z) in metres, got {origin!r}")
    return tuple(check_finite_float(f"origin[{i}]", v) for i, v in enumerate(origin))


def build_voxel_geometry(
    positions: torch.Tensor,
    *,
    voxel_size: float,
    origin: Sequence[float] | torch.Tensor | None = None,
    kernel_sizes: Sequence[int] = (3,),
) -> VoxelGeometry:
    """Voxelize ``positions [Q, 3]`` (metres, float32/64) into a :class:`VoxelGeometry`.

    ``voxel_size`` > 0 in metres; ``origin`` (default (0, 0, 0)) is the corner of voxel (0, 0, 0); neighbour
    tables are built for each odd size in ``kernel_sizes`` (more on demand via ``geometry.nbr(K)``).

    Raises:
        TypeError / ValueError: bad shapes, dtypes, non-finite values, or voxels outside ``[-2^20, 2^20-1]``.
    """
    import warp as wp

    from focusgs_warp.kernels import sparse_grid as sg

    # No finiteness check here (a host sync per build, one per completion block): NaN / inf rows fail voxelize's
    # range test, whose count is read anyway, and only then is the message told apart.
    check_tensor("positions", positions, ("Q", 3), dtype=_FLOATS)
    voxel_size = check_finite_float("voxel_size", voxel_size, minimum=0.0, strict=True)
    origin = _check_origin(origin)
    if not isinstance(kernel_sizes, Sequence):
        raise TypeError(f"kernel_sizes: expected a sequence of odd ints, got {type(kernel_sizes).__name__}")
    sizes = [_check_kernel_size(k) for k in kernel_sizes]
    init()
    with stream_scope(positions.device):
        pos = wp_view(positions.to(torch.float64), wp.vec3d)
        # One host read per build: the out-of-range count travels with the voxel count M.
        _coords, keys, bad = sg.voxelize_unread(pos, origin=origin, voxel_size=voxel_size)
        uniq = sg.unique_voxels(keys, out_of_range=bad)
        if uniq.out_of_range:
            if not bool(torch.isfinite(positions).all()):
                raise ValueError("positions: contains NaN or inf values")
            raise ValueError(
                f"positions: {uniq.out_of_range} of {positions.shape[0]} points fall outside the voxel coordinate "
                f"range [{sg.COORD_MIN}, {sg.COORD_MAX}] per axis for voxel_size={voxel_size} and origin={origin}"
            )
        m = uniq.num_voxels
        ids = wp_view(torch.arange(m, dtype=torch.int32, device=positions.device))
        # M distinct keys in >= 2M slots cannot overflow: no read of the overflow count.
        table = sg.hash_table_build(uniq.keys, ids, capacity=sg.table_capacity(m), check_overflow=False)
        start = torch_view(uniq.voxel_start)
        geometry = VoxelGeometry(
            voxel_size=voxel_size,
            origin=origin,
            coords=torch_view(uniq.coords).reshape(m, 3),
            point_to_voxel=torch_view(uniq.row_to_voxel),
            counts=(start[1:] - start[:-1]).to(torch.int32),
            voxel_start=start,
            sorted_points=torch_view(uniq.sorted_rows),
            table_keys=torch_view(table.keys),
            table_values=torch_view(table.values),
        )
    for k in sizes:
        geometry.nbr(k)
    return geometry


def conv3d_weight_to_sparse(weight: torch.Tensor) -> torch.Tensor:
    """Dense conv3d weight ``[C_out, C_in, K, K, K]`` (axes x, y, z) -> sparse layout ``[K^3, C_in, C_out]``."""
    c_out, c_in, k = weight.shape[0], weight.shape[1], weight.shape[2]
    return weight.permute(2, 3, 4, 1, 0).reshape(k ** 3, c_in, c_out)


# ---------------------------------------------------------------------------------------------------------
# autograd functions (hand-written Warp backward)
# ---------------------------------------------------------------------------------------------------------
def _pool(fn, x: torch.Tensor, sorted_points, voxel_start, point_to_voxel, *, rows: int, mean: bool) -> torch.Tensor:
    """``fn`` (a segment-reduce or gather launcher) of ``x`` into a new ``[rows, C]`` tensor."""
    from focusgs_warp.kernels import sparse_conv as sc

    out = x.new_empty(rows, x.shape[1])
    with stream_scope(out.device):
        pooling = sc.sparse_pooling(wp_view(sorted_points), wp_view(voxel_start), wp_view(point_to_voxel))
        fn(wp_view(x), pooling, wp_view(out), mean=mean)
    return out


class _PoolMean(torch.autograd.Function):
    """[Q, C] query features -> [M, C] voxel means."""

    @staticmethod
    def forward(ctx, features, sorted_points, voxel_start, point_to_voxel):
        from focusgs_warp.kernels import sparse_conv as sc

        ctx.save_for_backward(sorted_points, voxel_start, point_to_voxel)
        return _pool(sc.sparse_conv_segment_reduce_launch, features, sorted_points, voxel_start, point_to_voxel,
                     rows=voxel_start.shape[0] - 1, mean=True)

    @staticmethod
    def backward(ctx, adj_out):
        from focusgs_warp.kernels import sparse_conv as sc

        sorted_points, voxel_start, point_to_voxel = ctx.saved_tensors
        adj = _pool(sc.sparse_conv_gather_launch, adj_out.contiguous(), sorted_points, voxel_start, point_to_voxel,
                    rows=point_to_voxel.shape[0], mean=True)
        return adj, None, None, None


class _Unpool(torch.autograd.Function):
    """[M, C] voxel features -> [Q, C]: each query takes its voxel's row."""

    @staticmethod
    def forward(ctx, voxel_features, sorted_points, voxel_start, point_to_voxel):
        from focusgs_warp.kernels import sparse_conv as sc

        ctx.save_for_backward(sorted_points, voxel_start, point_to_voxel)
        return _pool(sc.sparse_conv_gather_launch, voxel_features, sorted_points, voxel_start, point_to_voxel,
                     rows=point_to_voxel.shape[0], mean=False)

    @staticmethod
    def backward(ctx, adj_out):
        from focusgs_warp.kernels import sparse_conv as sc

        sorted_points, voxel_start, point_to_voxel = ctx.saved_tensors
        adj = _pool(sc.sparse_conv_segment_reduce_launch, adj_out.contiguous(), sorted_points, voxel_start,
                    point_to_voxel, rows=voxel_start.shape[0] - 1, mean=False)
        return adj, None, None, None


ALGOS = ("auto", "simt", "tile")


def _use_tiles(algo: str, c_in: int, c_out: int, dtype: torch.dtype) -> bool:
    """Tiled implicit GEMM when asked, or on "auto" when channels are multiples of 8 and >= 16."""
    from focusgs_warp.kernels import sparse_conv as sc

    wdt = wp_float(dtype)
    fits = sc.tile_shape(c_in, wdt) is not None and sc.tile_shape(c_out, wdt) is not None
    if algo == "tile" and not fits:
        raise ValueError(f"algo: 'tile' needs channel counts divisible by 8, got C_in={c_in}, C_out={c_out}")
    return algo == "tile" or (algo == "auto" and fits and min(c_in, c_out) >= 16)


class _SubmConv(torch.autograd.Function):
    """Voxel features [M, C_in] -> [M, C_out] through the geometry's neighbour table."""

    @staticmethod
    def forward(ctx, x, weight, bias, geometry, kernel_size, tiles):
        from focusgs_warp.kernels import sparse_conv as sc

        nbr = geometry.nbr_t(kernel_size) if tiles else geometry.nbr(kernel_size)
        ctx.save_for_backward(x, weight, nbr)
        ctx.has_bias, ctx.tiles = bias is not None, tiles
        y = x.new_empty(x.shape[0], weight.shape[2])
        with stream_scope(x.device):
            if tiles:
                b2 = (bias if bias is not None else x.new_zeros(weight.shape[2])).reshape(1, -1)
                sc.sparse_conv_tile_fwd_launch(wp_view(x), wp_view(nbr), wp_view(weight), wp_view(b2), wp_view(y))
            else:
                sc.sparse_conv_fwd_launch(wp_view(x), wp_view(nbr), wp_view(weight), None if bias is None else wp_view(bias), wp_view(y))
        return y

    @staticmethod
    def backward(ctx, adj_y):
        from focusgs_warp.kernels import sparse_conv as sc

        x, weight, nbr = ctx.saved_tensors
        adj_y = adj_y.contiguous()
        adj_x = adj_w = adj_b = None
        with stream_scope(x.device):
            if ctx.needs_input_grad[0]:
                adj_x = torch.empty_like(x)
                weight_t = weight.detach().flip(0).transpose(1, 2).contiguous()  # mirrored offsets, W^T
                if ctx.tiles:
                    zeros = x.new_zeros(1, x.shape[1])
                    sc.sparse_conv_tile_fwd_launch(wp_view(adj_y), wp_view(nbr), wp_view(weight_t), wp_view(zeros), wp_view(adj_x))
                else:
                    sc.sparse_conv_fwd_launch(wp_view(adj_y), wp_view(nbr), wp_view(weight_t), None, wp_view(adj_x))
            if ctx.needs_input_grad[1]:
                adj_w = torch.empty_like(weight)
                sc.sparse_conv_weight_grad(wp_view(x), wp_view(adj_y), wp_view(nbr), wp_view(adj_w), tiled=ctx.tiles)
            if ctx.has_bias and ctx.needs_input_grad[2]:
                adj_b = adj_y.new_empty(weight.shape[2])
                sc.sparse_conv_bwd_bias_launch(wp_view(adj_y), wp_view(adj_b))
        return adj_x, adj_w, adj_b, None, None, None


# ---------------------------------------------------------------------------------------------------------
# functional API
# ---------------------------------------------------------------------------------------------------------
def _check_geometry(geometry) -> VoxelGeometry:
    if not isinstance(geometry, VoxelGeometry):
        raise TypeError(f"geometry: expected a VoxelGeometry, got {type(geometry).__name__}")
    return geometry


def _check_conv_args(geometry, features, weight, bias, *, rows: str, count: int) -> int:
    dims: dict[str, int] = {}
    check_tensor(rows, features, (count, "C"), dtype=_FLOATS, device=geometry.device)
    check_tensor("weight", weight, ("K^3", "C_in", "C_out"), dims=dims, dtype=features.dtype, device=geometry.device)
    if features.shape[1] != dims["C_in"]:  # the features are the usual culprit: name them, not the weight
        raise ValueError(f"{rows}: expected shape [{count}, C_in] with C_in={dims['C_in']} (the weight's input "
                         f"channels), got {list(features.shape)}")
    if dims["C_in"] == 0 or dims["C_out"] == 0:
        raise ValueError(f"weight: expected C_in, C_out >= 1, got shape {list(weight.shape)}")
    kk = weight.shape[0]
    k = round(kk ** (1.0 / 3.0))
    if k ** 3 != kk or k % 2 == 0:
        raise ValueError(f"weight: expected shape [K^3, C_in, C_out] with K odd, got {list(weight.shape)}")
    if bias is not None:
        check_tensor("bias", bias, (dims["C_out"],), dtype=features.dtype, device=geometry.device)
    return k


def voxel_pool(geometry: VoxelGeometry, features: torch.Tensor) -> torch.Tensor:
    """Mean of the query features ``[Q, C]`` per voxel -> ``[M, C]`` (differentiable)."""
    _check_geometry(geometry)
    check_tensor("features", features, (geometry.num_points, "C"), dtype=_FLOATS, device=geometry.device)
    init()
    return _PoolMean.apply(features.contiguous(), geometry.sorted_points, geometry.voxel_start,
                           geometry.point_to_voxel)


def voxel_unpool(geometry: VoxelGeometry, voxel_features: torch.Tensor) -> torch.Tensor:
    """Each query takes its voxel's row of ``voxel_features [M, C]`` -> ``[Q, C]`` (differentiable)."""
    _check_geometry(geometry)
    check_tensor("voxel_features", voxel_features, (geometry.num_voxels, "C"), dtype=_FLOATS, device=geometry.device)
    init()
    return _Unpool.apply(voxel_features.contiguous(), geometry.sorted_points, geometry.voxel_start,
                         geometry.point_to_voxel)


def sparse_conv3d_voxels(geometry: VoxelGeometry, voxel_features: torch.Tensor, weight: torch.Tensor,
                         bias: torch.Tensor | None = None, *, algo: str = "auto") -> torch.Tensor:
    """Submanifold conv of ``voxel_features [M, C_in]`` -> ``[M, C_out]``; ``weight [K^3, C_in, C_out]``.

    ``algo``: "simt" (one thread per output element), "tile" (tiled implicit GEMM, channels divisible by 8)
    or "auto" (tile when channels are multiples of 8 and >= 16). Both are exact fp32/fp64 and deterministic.
    """
    k = _check_conv_args(_check_geometry(geometry), voxel_features, weight, bias, rows="voxel_features",
                         count=geometry.num_voxels)
    if algo not in ALGOS:
        raise ValueError(f"algo: expected one of {ALGOS}, got {algo!r}")
    tiles = _use_tiles(algo, weight.shape[1], weight.shape[2], weight.dtype)
    init()
    return _SubmConv.apply(voxel_features.contiguous(), weight.contiguous(),
                           None if bias is None else bias.contiguous(), geometry, k, tiles)


def sparse_conv3d(geometry: VoxelGeometry, features: torch.Tensor, weight: torch.Tensor,
                  bias: torch.Tensor | None = None, *, algo: str = "auto") -> torch.Tensor:
    """Query-level submanifold conv: mean-pool ``features [Q, C_in]`` per voxel, convolve, gather -> ``[Q, C_out]``."""
    _check_conv_args(_check_geometry(geometry), features, weight, bias, rows="features", count=geometry.num_points)
    pooled = voxel_pool(geometry, features)
    return voxel_unpool(geometry, sparse_conv3d_voxels(geometry, pooled, weight, bias, algo=algo))


class SparseConv3d(nn.Module):
    """Submanifold sparse 3D conv over query points (spconv ``SubMConv3d`` semantics, mean-pooled duplicates).

    ``forward(positions [Q, 3] or VoxelGeometry, features [Q, C_in]) -> [Q, C_out]``. Passing positions builds
    the geometry each call; build it once with :func:`build_voxel_geometry` and pass it to share it between
    layers. ``weight [K^3, C_in, C_out]`` (layout in the module docstring) and ``bias [C_out]`` are drawn
    exactly as ``torch.nn.Conv3d`` draws them (same RNG stream, then permuted).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, *, voxel_size: float,
                 bias: bool = True, origin: Sequence[float] | None = None, device=None, dtype=None):
        super().__init__()
        self.in_channels = check_positive_int("in_channels", in_channels)
        self.out_channels = check_positive_int("out_channels", out_channels)
        self.kernel_size = _check_kernel_size(kernel_size)
        self.voxel_size = check_finite_float("voxel_size", voxel_size, minimum=0.0, strict=True)
        self.origin = _check_origin(origin)
        kw = {"device": device, "dtype": dtype}
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_channels, out_channels, **kw))
        self.bias = nn.Parameter(torch.empty(out_channels, **kw)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """torch.nn.Conv3d's init: kaiming_uniform(a=sqrt(5)) weight, bias U(+-1/sqrt(fan_in))."""
        k = self.kernel_size
        dense = torch.empty(self.out_channels, self.in_channels, k, k, k, device=self.weight.device,
                            dtype=self.weight.dtype)
        nn.init.kaiming_uniform_(dense, a=math.sqrt(5))
        with torch.no_grad():
            self.weight.copy_(conv3d_weight_to_sparse(dense))
            if self.bias is not None:
                fan_in = self.in_channels * k ** 3
                bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
                nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, geometry: VoxelGeometry | torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        if isinstance(features, torch.Tensor) and (features.dim() != 2 or features.shape[1] != self.in_channels):
            raise ValueError(f"features: expected shape [Q, {self.in_channels}] (this layer's in_channels), "
                             f"got {list(features.shape)}")
        if isinstance(geometry, torch.Tensor):
            geometry = build_voxel_geometry(geometry, voxel_size=self.voxel_size, origin=self.origin,
                                            kernel_sizes=(self.kernel_size,))
        elif isinstance(geometry, VoxelGeometry) and not math.isclose(geometry.voxel_size, self.voxel_size):
            raise ValueError(f"geometry: voxel_size {geometry.voxel_size} differs from this layer's {self.voxel_size}")
        if torch.is_autocast_enabled(features.device.type) and features.dtype in (torch.float16, torch.bfloat16):
            # the Warp kernels run in float32/64: under autocast the layer computes in its weight's dtype,
            # as autocast does for its float32 ops; outside autocast a dtype mismatch stays an error
            with torch.autocast(device_type=features.device.type, enabled=False):
                return sparse_conv3d(geometry, features.to(self.weight.dtype), self.weight, self.bias)
        return sparse_conv3d(geometry, features, self.weight, self.bias)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"voxel_size={self.voxel_size}, bias={self.bias is not None}")
