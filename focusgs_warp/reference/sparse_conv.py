"""Independent torch twins of ``focusgs_warp.ops.sparse_conv`` (tests and debugging only; no Warp).

Semantics twinned (see the op's docstring): voxel ``floor((p - origin) / voxel_size)`` in float64; queries of
one voxel are mean-pooled; submanifold conv (outputs only at occupied voxels, empty voxels read as zero);
each query takes its voxel's output. Weights are in the op's layout ``[K^3, C_in, C_out]``, offset index
``k = (dx + r) K^2 + (dy + r) K + (dz + r)``.

- :func:`sparse_conv3d_dense`: scatter-mean onto a dense ``[1, C, X, Y, Z]`` grid spanning the occupied
  bounding box, ``torch.nn.functional.conv3d`` (padding K//2), gather at the occupied voxels. Fully
  differentiable through torch autograd; refuses grids over ``max_cells``.
- :func:`sparse_conv3d_pairwise`: brute force over all voxel pairs (O(M^2) memory), for coordinates too far
  apart for a dense grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def voxelize_reference(positions: torch.Tensor, *, voxel_size: float, origin=(0.0, 0.0, 0.0)):
    """(coords [M, 3] int64 sorted lexicographically by (x, y, z), point_to_voxel [Q] int64, counts [M])."""
    o = torch.as_tensor(origin, dtype=torch.float64, device=positions.device)
    cells = torch.floor((positions.detach().to(torch.float64) - o) / float(voxel_size)).to(torch.int64)
    coords, inverse, counts = torch.unique(cells.reshape(-1, 3), dim=0, return_inverse=True, return_counts=True)
    return coords, inverse.reshape(-1), counts


def sparse_weight_to_conv3d(weight: torch.Tensor) -> torch.Tensor:
    """``[K^3, C_in, C_out]`` (offset index (dx, dy, dz) row-major) -> conv3d ``[C_out, C_in, Kx, Ky, Kz]``."""
    kk, c_in, c_out = weight.shape
    k = round(kk ** (1.0 / 3.0))
    w = weight.reshape(k, k, k, c_in, c_out)  # [kx, ky, kz, C_in, C_out]
    return w.permute(4, 3, 0, 1, 2)


def _mean_pool(features: torch.Tensor, point_to_voxel: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    m = counts.shape[0]
    sums = features.new_zeros(m, features.shape[1]).index_add(0, point_to_voxel, features)
    return sums / counts.to(features.dtype)[:, None]


def sparse_conv3d_dense(positions, features, weight, bias=None, *, voxel_size, origin=(0.0, 0.0, 0.0),
                        max_cells: int = 4_000_000) -> torch.Tensor:
    """Query outputs ``[Q, C_out]`` via a dense conv3d over the occupied bounding box."""
    coords, p2v, counts = voxelize_reference(positions, voxel_size=voxel_size, origin=origin)
    c_in, c_out = weight.shape[1], weight.shape[2]
    if coords.shape[0] == 0:
        return features.new_zeros(0, c_out)
    lo = coords.min(0).values
    ext = (coords.max(0).values - lo + 1).tolist()
    if ext[0] * ext[1] * ext[2] > max_cells:
        raise ValueError(f"positions: dense grid of {ext} cells exceeds max_cells={max_cells}")
    vox = _mean_pool(features, p2v, counts)
    rel = coords - lo
    grid = features.new_zeros(ext[0], ext[1], ext[2], c_in)
    grid = grid.index_put((rel[:, 0], rel[:, 1], rel[:, 2]), vox)
    dense = grid.permute(3, 0, 1, 2)[None]  # [1, C_in, X, Y, Z]
    w = sparse_weight_to_conv3d(weight)
    out = F.conv3d(dense, w, bias, padding=w.shape[-1] // 2)[0]  # [C_out, X, Y, Z]
    out_vox = out[:, rel[:, 0], rel[:, 1], rel[:, 2]].T
    return out_vox[p2v]


def sparse_conv3d_pairwise(positions, features, weight, bias=None, *, voxel_size,
                           origin=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """Query outputs ``[Q, C_out]`` by comparing every voxel pair's coordinate difference with every offset."""
    coords, p2v, counts = voxelize_reference(positions, voxel_size=voxel_size, origin=origin)
    kk, _, c_out = weight.shape
    if coords.shape[0] == 0:
        return features.new_zeros(0, c_out)
    k = round(kk ** (1.0 / 3.0))
    r = k // 2
    vox = _mean_pool(features, p2v, counts)
    diff = coords[None, :, :] - coords[:, None, :]  # [M_out, M_in, 3]: neighbour minus centre
    out = features.new_zeros(coords.shape[0], c_out)
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            for dz in range(-r, r + 1):
                idx = (dx + r) * k * k + (dy + r) * k + (dz + r)
                hit = (diff == torch.tensor([dx, dy, dz], device=coords.device)).all(-1).to(features.dtype)
                out = out + hit @ vox @ weight[idx]
    if bias is not None:
        out = out + bias
    return out[p2v]
