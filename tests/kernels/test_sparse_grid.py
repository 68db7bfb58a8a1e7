"""Tests of the Warp voxel hash grid (focusgs_warp.kernels.sparse_grid) against numpy / python dicts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import warp as wp

from focusgs_warp.kernels import sparse_grid as sg


def _coords_array(coords: np.ndarray, wdev: str) -> wp.array:
    return wp.array(coords.astype(np.int32), dtype=wp.vec3i, device=wdev)


def _np_pack(c: np.ndarray) -> np.ndarray:
    b = 1 << 20
    c = c.astype(np.int64) + b
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def test_table_capacity_is_pow2_at_half_load():
    """Capacity is a power of two >= 16 with load factor <= 0.5."""
    for n in [0, 1, 7, 8, 9, 1000, 1024, 1025, 65537]:
        cap = sg.table_capacity(n)
        assert cap & (cap - 1) == 0 and cap >= 16 and n <= cap // 2


def test_pack_keys_at_range_limits(wdev):
    """Keys at the coordinate limits match the documented packing and unpack back exactly."""
    lo, hi = sg.COORD_MIN, sg.COORD_MAX
    coords = np.array(list(itertools.product([lo, -1, 0, hi], repeat=3)), dtype=np.int32)
    keys, bad = sg.pack_coords(_coords_array(coords, wdev))
    assert bad == 0
    np.testing.assert_array_equal(keys.numpy(), _np_pack(coords))
    assert (keys.numpy() >= 0).all()
    uniq = sg.unique_voxels(keys)
    order = np.lexsort((coords[:, 2], coords[:, 1], coords[:, 0]))
    np.testing.assert_array_equal(uniq.coords.numpy(), coords[order])


def test_pack_counts_out_of_range(wdev):
    """Coordinates one past either limit are counted and get the empty key."""
    coords = np.array([[0, 0, 0], [sg.COORD_MAX + 1, 0, 0], [0, sg.COORD_MIN - 1, 0], [5, 5, 5]])
    keys, bad = sg.pack_coords(_coords_array(coords, wdev))
    assert bad == 2
    assert keys.numpy()[1] == sg.EMPTY_KEY and keys.numpy()[2] == sg.EMPTY_KEY


@pytest.mark.parametrize("load", [0.5, 0.97, 1.0])
def test_hash_insert_lookup_matches_dict(wdev, load):
    """Lookups of present and absent keys agree with a dict, up to a completely full table."""
    rng = np.random.default_rng(1)
    cap = 1024
    n = int(cap * load)
    coords = np.unique(rng.integers(-3000, 3000, size=(3 * n, 3)), axis=0)[:n]
    rng.shuffle(coords)
    keys = _np_pack(coords)
    values = rng.permutation(n).astype(np.int32)
    table = sg.hash_table_build(wp.array(keys, dtype=wp.int64, device=wdev),
                                wp.array(values, dtype=wp.int32, device=wdev), capacity=cap)
    assert (table.keys.numpy() != sg.EMPTY_KEY).sum() == n
    absent = _np_pack(rng.integers(4000, 5000, size=(200, 3)))
    query = np.concatenate([keys, absent])
    found = sg.hash_table_lookup(table, wp.array(query, dtype=wp.int64, device=wdev)).numpy()
    np.testing.assert_array_equal(found[:n], values)
    np.testing.assert_array_equal(found[n:], -1)


def test_hash_overflow_raises(wdev):
    """More keys than slots is an error, not a silent drop."""
    keys = wp.array(np.arange(17, dtype=np.int64), dtype=wp.int64, device=wdev)
    values = wp.array(np.arange(17, dtype=np.int32), dtype=wp.int32, device=wdev)
    with pytest.raises(RuntimeError, match="overflow"):
        sg.hash_table_build(keys, values, capacity=16)
    with pytest.raises(ValueError, match="capacity"):
        sg.hash_table_build(keys, values, capacity=48)


def test_voxelize_matches_numpy_floor(wdev):
    """Voxel coords are floor((p - origin) / voxel_size) per axis, negative coordinates included."""
    rng = np.random.default_rng(2)
    pos = rng.normal(size=(500, 3)) * 5.0
    origin, vs = (0.3, -1.2, 2.0), 0.37
    coords, keys, bad = sg.voxelize(wp.array(pos, dtype=wp.vec3d, device=wdev), origin=origin, voxel_size=vs)
    expect = np.floor((pos - np.array(origin)) / vs).astype(np.int32)
    assert bad == 0
    np.testing.assert_array_equal(coords.numpy(), expect)
    np.testing.assert_array_equal(keys.numpy(), _np_pack(expect))


def test_voxelize_flags_out_of_range(wdev):
    """Points beyond 2^20 voxels from the origin are counted as out of range."""
    pos = np.array([[0.0, 0.0, 0.0], [2.0e6, 0.0, 0.0], [0.0, 0.0, -2.0e6]])
    _coords, keys, bad = sg.voxelize(wp.array(pos, dtype=wp.vec3d, device=wdev), origin=(0, 0, 0), voxel_size=1.0)
    assert bad == 2 and keys.numpy()[0] >= 0


def test_unique_voxels_reads_out_of_range_with_the_voxel_count(wdev):
    """voxelize_unread + unique_voxels(out_of_range=...) give voxelize's count and, without bad rows, the same
    voxels as unique_voxels alone."""
    pos = np.array([[0.5, 0.0, 0.0], [2.0e6, 0.0, 0.0], [0.0, np.nan, 0.0], [3.2, 1.0, -4.0], [0.7, 0.2, 0.1]])
    _coords, keys, bad = sg.voxelize_unread(wp.array(pos, dtype=wp.vec3d, device=wdev), origin=(0, 0, 0),
                                           voxel_size=1.0)
    assert sg.unique_voxels(keys, out_of_range=bad).out_of_range == 2
    good = pos[[0, 3, 4]]
    _coords, keys, bad = sg.voxelize_unread(wp.array(good, dtype=wp.vec3d, device=wdev), origin=(0, 0, 0),
                                           voxel_size=1.0)
    uniq = sg.unique_voxels(keys, out_of_range=bad)
    assert uniq.out_of_range == 0 and uniq.num_voxels == 2
    np.testing.assert_array_equal(uniq.coords.numpy(), np.unique(np.floor(good).astype(np.int32), axis=0))


def test_hash_table_unchecked_at_table_capacity_finds_every_key(wdev):
    """check_overflow=False (no host read) at table_capacity(M): every stored key is found, absent keys are not."""
    rng = np.random.default_rng(5)
    keys = np.unique(rng.integers(0, 1 << 40, size=3000))
    values = np.arange(len(keys), dtype=np.int32)
    table = sg.hash_table_build(wp.array(keys, dtype=wp.int64, device=wdev), wp.array(values, device=wdev),
                                capacity=sg.table_capacity(len(keys)), check_overflow=False)
    found = sg.hash_table_lookup(table, wp.array(keys, dtype=wp.int64, device=wdev)).numpy()
    np.testing.assert_array_equal(found, values)
    absent = np.setdiff1d(rng.integers(0, 1 << 40, size=500), keys)
    assert (sg.hash_table_lookup(table, wp.array(absent, dtype=wp.int64, device=wdev)).numpy() == -1).all()


def test_unique_voxels_matches_numpy_unique(wdev):
    """Unique voxels, point -> voxel map and CSR groups equal np.unique's, in key order."""
    rng = np.random.default_rng(3)
    coords = rng.integers(-4, 4, size=(700, 3))
    keys, _ = sg.pack_coords(_coords_array(coords, wdev))
    uniq = sg.unique_voxels(keys)
    expect, inverse = np.unique(coords, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    np.testing.assert_array_equal(uniq.coords.numpy(), expect)
    np.testing.assert_array_equal(uniq.row_to_voxel.numpy(), inverse)
    start, rows = uniq.voxel_start.numpy(), uniq.sorted_rows.numpy()
    assert start[0] == 0 and start[-1] == len(coords)
    for v in range(len(expect)):
        np.testing.assert_array_equal(rows[start[v]:start[v + 1]], np.flatnonzero(inverse == v))


def test_unique_voxels_empty(wdev):
    """Zero rows give zero voxels and a one-entry CSR."""
    uniq = sg.unique_voxels(wp.empty(0, dtype=wp.int64, device=wdev))
    assert uniq.num_voxels == 0 and uniq.voxel_start.numpy().tolist() == [0]


def _brute_neighbours(coords: np.ndarray, k: int) -> np.ndarray:
    index = {tuple(c): i for i, c in enumerate(coords.tolist())}
    r = k // 2
    offsets = list(itertools.product(range(-r, r + 1), repeat=3))  # (dx, dy, dz), dz fastest
    return np.array([[index.get((c[0] + o[0], c[1] + o[1], c[2] + o[2]), -1) for o in offsets]
                     for c in coords.tolist()], dtype=np.int32).reshape(len(coords), k ** 3)


def _build(coords: np.ndarray, wdev: str, k: int, capacity: int | None = None) -> np.ndarray:
    keys, _ = sg.pack_coords(_coords_array(coords, wdev))
    uniq = sg.unique_voxels(keys)
    ids = wp.array(np.arange(uniq.num_voxels, dtype=np.int32), device=wdev)
    table = sg.hash_table_build(uniq.keys, ids, capacity=capacity or sg.table_capacity(uniq.num_voxels))
    return uniq.coords.numpy(), sg.neighbour_table(uniq.coords, table, kernel_size=k).numpy()


@pytest.mark.parametrize("k", [1, 3, 5])
def test_neighbour_table_matches_bruteforce(wdev, k):
    """nbr[m, k] is the voxel at coords[m] + offset(k) or -1, for K = 1, 3, 5."""
    rng = np.random.default_rng(4)
    coords = rng.integers(-5, 5, size=(400, 3))
    ucoords, nbr = _build(coords, wdev, k)
    np.testing.assert_array_equal(nbr, _brute_neighbours(ucoords, k))


def test_neighbour_table_full_table_and_edges(wdev):
    """Neighbours are exact with a nearly full table and at the coordinate range limits (no wrap-around)."""
    rng = np.random.default_rng(5)
    hi, lo = sg.COORD_MAX, sg.COORD_MIN
    block = np.array(list(itertools.product(range(4), repeat=3)))
    coords = np.concatenate([block + [hi - 3, 0, 0], block + [lo, lo, lo], rng.integers(-9, 9, size=(200, 3))])
    n = len(np.unique(coords, axis=0))
    ucoords, nbr = _build(coords, wdev, 3, capacity=1 << (n - 1).bit_length())  # load factor > 0.5
    np.testing.assert_array_equal(nbr, _brute_neighbours(ucoords, 3))


def test_grid_build_repeatable(wdev):
    """Two builds of the same points give identical ids, maps and neighbour tables."""
    rng = np.random.default_rng(6)
    coords = rng.integers(-20, 20, size=(3000, 3))
    runs = [_build(coords, wdev, 3) for _ in range(2)]
    for a, b in zip(runs[0], runs[1]):
        np.testing.assert_array_equal(a, b)
