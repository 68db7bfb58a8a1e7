"""Voxel hash grid for submanifold sparse convolution: voxelization, unique voxels, hash map, neighbours.

Pure Warp (never imports torch); the torch boundary is ``focusgs_warp.ops.sparse_conv``.

Keys. An integer voxel coordinate ``(x, y, z)``, each axis in ``[COORD_MIN, COORD_MAX] = [-2^20, 2^20 - 1]``,
is packed into one non-negative int64 ``((x + 2^20) << 42) | ((y + 2^20) << 21) | (z + 2^20)`` (21 bits per
axis, 63 bits in all). Key order is lexicographic ``(x, y, z)`` order, and ``EMPTY_KEY = -1`` never collides
with a packed key.

Hash table. Open addressing with linear probing over a power-of-two ``capacity``; slots are claimed with
``wp.atomic_cas`` on the int64 key array, the value (voxel id, int32) is written by the claiming thread. The
hash is the splitmix64 finaliser. Callers keep the load factor at most 0.5 (see :func:`table_capacity`); the
kernels themselves stay correct up to a full table (probing is bounded by ``capacity``).

Determinism. Voxel ids come from a stable radix sort of the keys (id = rank of the voxel's key), not from
the order in which threads win the CAS, so ids, the point -> voxel map and the neighbour table are
identical run to run on every device. Slot positions inside the table may differ between CUDA runs; lookups
do not.

Neighbour offsets. For kernel size ``K`` (odd), offset index ``k = (dx + r) K^2 + (dy + r) K + (dz + r)``
with ``r = K // 2`` and ``dx, dy, dz`` in ``[-r, r]`` along x, y, z; ``nbr[m, k]`` is the voxel at
``coords[m] + (dx, dy, dz)`` or -1. Offsets ``k`` and ``K^3 - 1 - k`` are mirrors; the centre is ``K^3 // 2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from focusgs_warp.kernels.generic import fill_struct

wp.set_module_options({"enable_backward": False})

COORD_BITS = 21
COORD_MIN = -(1 << (COORD_BITS - 1))
COORD_MAX = (1 << (COORD_BITS - 1)) - 1
EMPTY_KEY = -1
KEY_BITS = 3 * COORD_BITS

_BIAS = wp.constant(1 << (COORD_BITS - 1))
_MASK21 = wp.constant((1 << COORD_BITS) - 1)
_CMIN = wp.constant(COORD_MIN)
_CMAX = wp.constant(COORD_MAX)


@wp.struct
class SparseHashTable:
    """Open-addressing int64 -> int32 map on one device: ``keys`` (EMPTY_KEY where free) and ``values``, both of
    a power-of-two length ``capacity``."""

    keys: wp.array(dtype=wp.int64)
    values: wp.array(dtype=wp.int32)


# ---------------------------------------------------------------------------------------------------------
# Device functions
# ---------------------------------------------------------------------------------------------------------
@wp.func
def sparse_pack_key(c: wp.vec3i) -> wp.int64:
    """Pack an in-range voxel coordinate into its int64 key (see module docstring)."""
    x = wp.int64(c[0] + _BIAS)
    y = wp.int64(c[1] + _BIAS)
    z = wp.int64(c[2] + _BIAS)
    return (x << wp.int64(42)) | (y << wp.int64(21)) | z


@wp.func
def sparse_unpack_key(key: wp.int64) -> wp.vec3i:
    """Inverse of :func:`sparse_pack_key`."""
    m = wp.int64(_MASK21)
    x = wp.int32((key >> wp.int64(42)) & m) - _BIAS
    y = wp.int32((key >> wp.int64(21)) & m) - _BIAS
    z = wp.int32(key & m) - _BIAS
    return wp.vec3i(x, y, z)


@wp.func
def sparse_in_range(c: wp.vec3i) -> wp.bool:
    ok = bool(True)
    for a in range(3):
        if c[a] < _CMIN or c[a] > _CMAX:
            ok = False
    return ok


@wp.func
def sparse_hash(key: wp.int64) -> wp.int64:
    """splitmix64 finaliser of the key, as a non-negative int64."""
    z = wp.uint64(key)
    z = (z ^ (z >> wp.uint64(30))) * wp.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> wp.uint64(27))) * wp.uint64(0x94D049BB133111EB)
    z = z ^ (z >> wp.uint64(31))
    return wp.int64(z & wp.uint64(0x7FFFFFFFFFFFFFFF))


@wp.func
def sparse_hash_find(key: wp.int64, table: SparseHashTable) -> wp.int32:
    """Value stored for ``key``, or -1 when absent (at most ``capacity`` probes)."""
    capacity = table.keys.shape[0]
    mask = wp.int64(capacity - 1)
    slot = sparse_hash(key) & mask
    result = wp.int32(-1)
    for _probe in range(capacity):
        k = table.keys[wp.int32(slot)]
        if k == key:
            result = table.values[wp.int32(slot)]
            break
        if k == wp.int64(EMPTY_KEY):
            break
        slot = (slot + wp.int64(1)) & mask
    return result


@wp.func
def sparse_offset(k: int, kernel_size: int) -> wp.vec3i:
    """(dx, dy, dz) of offset index ``k`` (see module docstring)."""
    r = kernel_size // 2
    return wp.vec3i(k // (kernel_size * kernel_size) - r, (k // kernel_size) % kernel_size - r, k % kernel_size - r)


# ---------------------------------------------------------------------------------------------------------
# Kernels (inputs first, outputs last)
# ---------------------------------------------------------------------------------------------------------
@wp.kernel
def sparse_voxelize(
    positions: wp.array(dtype=wp.vec3d),
    origin: wp.vec3d,
    voxel_size: wp.float64,
    coords: wp.array(dtype=wp.vec3i),
    keys: wp.array(dtype=wp.int64),
    out_of_range: wp.array(dtype=wp.int32),
):
    """coords = floor((p - origin) / voxel_size); keys packed; out-of-range (or NaN) rows counted, key -1."""
    i = wp.tid()
    p = positions[i]
    c = wp.vec3i(0, 0, 0)
    ok = bool(True)
    for a in range(3):
        f = wp.floor((p[a] - origin[a]) / voxel_size)
        if f >= wp.float64(COORD_MIN) and f <= wp.float64(COORD_MAX):
            c[a] = wp.int32(f)
        else:
            ok = False
    coords[i] = c
    if ok:
        keys[i] = sparse_pack_key(c)
    else:
        keys[i] = wp.int64(EMPTY_KEY)
        wp.atomic_add(out_of_range, 0, 1)


@wp.kernel
def sparse_pack_coords(coords: wp.array(dtype=wp.vec3i), keys: wp.array(dtype=wp.int64), out_of_range: wp.array(dtype=wp.int32)):
    """Keys of integer coordinates; out-of-range rows counted and given key -1."""
    i = wp.tid()
    c = coords[i]
    if sparse_in_range(c):
        keys[i] = sparse_pack_key(c)
    else:
        keys[i] = wp.int64(EMPTY_KEY)
        wp.atomic_add(out_of_range, 0, 1)


@wp.kernel
def sparse_iota(out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = i


@wp.kernel
def sparse_mark_heads(sorted_keys: wp.array(dtype=wp.int64), heads: wp.array(dtype=wp.int32)):
    """heads[i] = 1 where a run of equal sorted keys starts."""
    i = wp.tid()
    if i == 0 or sorted_keys[i] != sorted_keys[i - 1]:
        heads[i] = 1
    else:
        heads[i] = 0


@wp.kernel
def sparse_unique_scatter(
    sorted_keys: wp.array(dtype=wp.int64),
    sorted_rows: wp.array(dtype=wp.int32),
    rank: wp.array(dtype=wp.int32),
    unique_keys: wp.array(dtype=wp.int64),
    unique_coords: wp.array(dtype=wp.vec3i),
    voxel_start: wp.array(dtype=wp.int32),
    row_to_voxel: wp.array(dtype=wp.int32),
):
    """Voxel id = rank - 1 of the sorted key; CSR starts of each voxel's rows (in sorted order)."""
    i = wp.tid()
    v = rank[i] - 1
    row_to_voxel[sorted_rows[i]] = v
    n = sorted_keys.shape[0]
    if i == 0 or sorted_keys[i] != sorted_keys[i - 1]:
        unique_keys[v] = sorted_keys[i]
        unique_coords[v] = sparse_unpack_key(sorted_keys[i])
        voxel_start[v] = i
    if i == n - 1:
        voxel_start[v + 1] = n


@wp.kernel
def sparse_hash_insert(
    keys: wp.array(dtype=wp.int64),
    values: wp.array(dtype=wp.int32),
    # outputs
    table: SparseHashTable,
    overflow: wp.array(dtype=wp.int32),
):
    """Insert distinct keys (CAS claim, linear probing); a key already present gets its value overwritten."""
    i = wp.tid()
    key = keys[i]
    capacity = table.keys.shape[0]
    mask = wp.int64(capacity - 1)
    slot = sparse_hash(key) & mask
    done = bool(False)
    for _probe in range(capacity):
        prev = wp.atomic_cas(table.keys, wp.int32(slot), wp.int64(EMPTY_KEY), key)
        if prev == wp.int64(EMPTY_KEY) or prev == key:
            table.values[wp.int32(slot)] = values[i]
            done = True
            break
        slot = (slot + wp.int64(1)) & mask
    if not done:
        wp.atomic_add(overflow, 0, 1)


@wp.kernel
def sparse_hash_lookup(
    keys: wp.array(dtype=wp.int64),
    table: SparseHashTable,
    # outputs
    values: wp.array(dtype=wp.int32),
):
    """values[i] = stored value of keys[i], or -1."""
    i = wp.tid()
    values[i] = sparse_hash_find(keys[i], table)


@wp.kernel
def sparse_neighbours(
    coords: wp.array(dtype=wp.vec3i),
    kernel_size: int,
    table: SparseHashTable,
    # outputs
    nbr: wp.array2d(dtype=wp.int32),
):
    """Half-offset submanifold map: thread (m, k), k <= K^3 // 2, fills nbr[m, k] and its mirror entry.

    ``nbr`` must be filled with -1 beforehand. If voxel u = coords[m] + off(k) exists then m is u's neighbour
    at the mirrored offset K^3 - 1 - k; every entry has exactly one writer.
    """
    m, k = wp.tid()
    kk = kernel_size * kernel_size * kernel_size
    centre = kk // 2
    if k == centre:
        nbr[m, k] = m
        return
    c = coords[m] + sparse_offset(k, kernel_size)
    if not sparse_in_range(c):
        return
    u = sparse_hash_find(sparse_pack_key(c), table)
    if u >= 0:
        nbr[m, k] = u
        nbr[u, kk - 1 - k] = m


# ---------------------------------------------------------------------------------------------------------
# Launchers (one per kernel, ``<kernel>_launch``; caller-allocated outputs, no host sync)
# ---------------------------------------------------------------------------------------------------------
def sparse_voxelize_launch(positions, origin, voxel_size: float, coords, keys, out_of_range) -> None:
    """Voxel coords and keys of ``positions [Q] vec3d``; out-of-range rows counted into ``out_of_range[0]``."""
    if positions.shape[0]:
        wp.launch(sparse_voxelize, dim=positions.shape[0], inputs=[positions, wp.vec3d(*origin), float(voxel_size)],
                  outputs=[coords, keys, out_of_range], device=positions.device)


def sparse_pack_coords_launch(coords, keys, out_of_range) -> None:
    """Keys of ``coords [Q] vec3i``; out-of-range rows counted into ``out_of_range[0]``."""
    if coords.shape[0]:
        wp.launch(sparse_pack_coords, dim=coords.shape[0], inputs=[coords], outputs=[keys, out_of_range],
                  device=coords.device)


def sparse_iota_launch(out) -> None:
    """out[i] = i."""
    if out.shape[0]:
        wp.launch(sparse_iota, dim=out.shape[0], outputs=[out], device=out.device)


def sparse_mark_heads_launch(sorted_keys, heads) -> None:
    """heads[i] = 1 where a run of equal sorted keys starts, else 0."""
    if sorted_keys.shape[0]:
        wp.launch(sparse_mark_heads, dim=sorted_keys.shape[0], inputs=[sorted_keys], outputs=[heads],
                  device=sorted_keys.device)


def sparse_unique_scatter_launch(sorted_keys, sorted_rows, rank, unique_keys, unique_coords, voxel_start,
                                 row_to_voxel) -> None:
    """Unique keys / coords, CSR ``voxel_start`` and ``row_to_voxel`` from the inclusive ``rank`` of the heads."""
    if sorted_keys.shape[0]:
        wp.launch(sparse_unique_scatter, dim=sorted_keys.shape[0], inputs=[sorted_keys, sorted_rows, rank],
                  outputs=[unique_keys, unique_coords, voxel_start, row_to_voxel], device=sorted_keys.device)


def sparse_hash_insert_launch(keys, values, table: SparseHashTable, overflow) -> None:
    """Insert ``keys[i] -> values[i]``; keys that find no slot are counted into ``overflow[0]``."""
    if keys.shape[0]:
        wp.launch(sparse_hash_insert, dim=keys.shape[0], inputs=[keys, values], outputs=[table, overflow],
                  device=keys.device)


def sparse_hash_lookup_launch(keys, table: SparseHashTable, values) -> None:
    """values[i] = stored value of keys[i], or -1."""
    if keys.shape[0]:
        wp.launch(sparse_hash_lookup, dim=keys.shape[0], inputs=[keys, table], outputs=[values], device=keys.device)


def sparse_neighbours_launch(coords, kernel_size: int, table: SparseHashTable, nbr) -> None:
    """Fill ``nbr [M, K^3]`` (pre-filled with -1) from the voxel ids stored in ``table``."""
    if coords.shape[0]:
        wp.launch(sparse_neighbours, dim=(coords.shape[0], kernel_size ** 3 // 2 + 1),
                  inputs=[coords, int(kernel_size), table], outputs=[nbr], device=coords.device)


# ---------------------------------------------------------------------------------------------------------
# Pipelines (allocate, launch, scan / sort; may sync the host for a count); named for what they return
# ---------------------------------------------------------------------------------------------------------
def sparse_hash_table(keys: wp.array, values: wp.array) -> SparseHashTable:
    """``SparseHashTable`` view of existing ``keys [T]`` int64 and ``values [T]`` int32 arrays."""
    return fill_struct(SparseHashTable, keys=keys, values=values)




def table_capacity(count: int, *, max_load: float = 0.5) -> int:
    """Smallest power of two >= count / max_load (at least 16)."""
    need = max(16, int(np.ceil(max(count, 1) / max_load)))
    return 1 << (need - 1).bit_length()


def hash_table_build(keys: wp.array, values: wp.array, *, capacity: int, check_overflow: bool = True) -> SparseHashTable:
    """Table of ``capacity`` (a power of two) slots holding ``keys[i] -> values[i]`` (keys distinct, >= 0).

    Raises RuntimeError if the table overflows (more keys than slots), found by one host read of the overflow
    count. ``check_overflow=False`` skips that read where overflow cannot happen: distinct keys no more than
    ``capacity`` (each insert probes every slot), e.g. ``capacity=table_capacity(len(keys))``.
    """
    if capacity <= 0 or capacity & (capacity - 1):
        raise ValueError(f"capacity: expected a positive power of two, got {capacity}")
    device = keys.device
    table = sparse_hash_table(wp.full(capacity, EMPTY_KEY, dtype=wp.int64, device=device),
                              wp.zeros(capacity, dtype=wp.int32, device=device))
    overflow = wp.zeros(1, dtype=wp.int32, device=device)
    if keys.shape[0]:
        sparse_hash_insert_launch(keys, values, table, overflow)
        if check_overflow and int(overflow.numpy()[0]):
            raise RuntimeError(f"hash table overflow: {keys.shape[0]} keys do not fit {capacity} slots")
    return table


def hash_table_lookup(table: SparseHashTable, keys: wp.array) -> wp.array:
    """int32 values of ``keys`` (-1 where absent)."""
    out = wp.empty(keys.shape[0], dtype=wp.int32, device=keys.device)
    sparse_hash_lookup_launch(keys, table, out)
    return out


def voxelize_unread(positions: wp.array, *, origin, voxel_size: float) -> tuple[wp.array, wp.array, wp.array]:
    """:func:`voxelize` without the host read: the out-of-range count stays a device array ``[1]`` int32
    (hand it to :func:`unique_voxels` as ``out_of_range`` to read it with the voxel count)."""
    device = positions.device
    q = positions.shape[0]
    coords = wp.empty(q, dtype=wp.vec3i, device=device)
    keys = wp.empty(q, dtype=wp.int64, device=device)
    bad = wp.zeros(1, dtype=wp.int32, device=device)
    if q:
        sparse_voxelize_launch(positions, origin, voxel_size, coords, keys, bad)
    return coords, keys, bad


def voxelize(positions: wp.array, *, origin, voxel_size: float) -> tuple[wp.array, wp.array, int]:
    """Voxel coords (vec3i), keys (int64) and the number of out-of-range rows of ``positions`` [Q] vec3d."""
    coords, keys, bad = voxelize_unread(positions, origin=origin, voxel_size=voxel_size)
    return coords, keys, int(bad.numpy()[0]) if positions.shape[0] else 0


def pack_coords(coords: wp.array) -> tuple[wp.array, int]:
    """Keys (int64) of integer coords (vec3i) and the number of out-of-range rows."""
    keys = wp.empty(coords.shape[0], dtype=wp.int64, device=coords.device)
    bad = wp.zeros(1, dtype=wp.int32, device=coords.device)
    sparse_pack_coords_launch(coords, keys, bad)
    return keys, int(bad.numpy()[0]) if coords.shape[0] else 0


@dataclass
class UniqueVoxels:
    """Distinct voxels of Q rows, sorted by key (x, then y, then z).

    keys [M] int64, coords [M] vec3i, voxel_start [M+1] int32 (voxel v owns ``sorted_rows[voxel_start[v]:
    voxel_start[v+1]]``), sorted_rows [Q] int32 (rows in key order, ties by row index), row_to_voxel [Q] int32.
    """

    keys: wp.array
    coords: wp.array
    voxel_start: wp.array
    sorted_rows: wp.array
    row_to_voxel: wp.array
    out_of_range: int = 0

    @property
    def num_voxels(self) -> int:
        return self.keys.shape[0]


def unique_voxels(keys: wp.array, *, out_of_range: wp.array | None = None) -> UniqueVoxels:
    """Deterministic dedupe of valid (>= 0) int64 keys [Q] by a stable radix sort; one host sync for M.

    ``out_of_range`` (optional, a device ``[1]`` int32 count from :func:`voxelize_unread`) is read in the same
    sync and returned as ``UniqueVoxels.out_of_range``; where it is > 0 the keys held invalid (-1) rows, which
    form a voxel of their own, so the caller must raise before using the result.
    """
    device = keys.device
    q = keys.shape[0]
    if q == 0:
        empty_i = wp.empty(0, dtype=wp.int32, device=device)
        return UniqueVoxels(wp.empty(0, dtype=wp.int64, device=device), wp.empty(0, dtype=wp.vec3i, device=device),
                            wp.zeros(1, dtype=wp.int32, device=device), empty_i, empty_i)
    sort_keys = wp.empty(2 * q, dtype=wp.int64, device=device)
    sort_rows = wp.empty(2 * q, dtype=wp.int32, device=device)
    wp.copy(sort_keys, keys, count=q)
    sparse_iota_launch(sort_rows[:q])
    wp.utils.radix_sort_pairs(sort_keys, sort_rows, q, end_bit=KEY_BITS)
    sorted_keys, sorted_rows = sort_keys[:q], sort_rows[:q]
    heads = wp.empty(q, dtype=wp.int32, device=device)
    rank = wp.empty(q, dtype=wp.int32, device=device)
    sparse_mark_heads_launch(sorted_keys, heads)
    wp.utils.array_scan(heads, rank, inclusive=True)
    if out_of_range is None:
        m, bad = int(rank[q - 1:q].numpy()[0]), 0
    else:  # both counts in one read
        counts = wp.empty(2, dtype=wp.int32, device=device)
        wp.copy(counts, rank, dest_offset=0, src_offset=q - 1, count=1)
        wp.copy(counts, out_of_range, dest_offset=1, src_offset=0, count=1)
        m, bad = (int(v) for v in counts.numpy())
    out = UniqueVoxels(wp.empty(m, dtype=wp.int64, device=device), wp.empty(m, dtype=wp.vec3i, device=device),
                       wp.empty(m + 1, dtype=wp.int32, device=device), wp.clone(sorted_rows),
                       wp.empty(q, dtype=wp.int32, device=device), out_of_range=bad)
    sparse_unique_scatter_launch(sorted_keys, sorted_rows, rank, out.keys, out.coords, out.voxel_start,
                                 out.row_to_voxel)
    return out


def neighbour_table(coords: wp.array, table: SparseHashTable, *, kernel_size: int) -> wp.array:
    """nbr [M, K^3] int32 of voxels ``coords`` [M] vec3i stored in ``table`` (values = voxel ids), -1 missing."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size: expected an odd int >= 1, got {kernel_size}")
    m = coords.shape[0]
    kk = kernel_size ** 3
    nbr = wp.full((m, kk), -1, dtype=wp.int32, device=coords.device)
    sparse_neighbours_launch(coords, kernel_size, table, nbr)
    return nbr
