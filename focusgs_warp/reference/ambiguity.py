"""Brute-force numpy/torch twins of ``focusgs_warp.ops.ambiguity``, ``.lifting`` and ``.sampling``.

Independent of the Warp kernels (tests and debugging only): explicit edge padding and shifted slices for the
gradient, a loop over window offsets for the dilation, a per-pixel float64 loop for the lifting and
``torch.searchsorted`` for the query sampling. Same equations, border rules and conventions as the ops.
"""

from __future__ import annotations

import numpy as np
import torch


def gradient_magnitude_reference(depth: np.ndarray, *, depth_range=(0.0, 100.0)) -> np.ndarray:
    """E of each view: ``[V, H, W]`` depth (metres) -> ``[V, H, W]`` float64, replicate border."""
    z = np.clip(np.asarray(depth, dtype=np.float64), depth_range[0], depth_range[1])
    zp = np.pad(z, ((0, 0), (1, 1), (1, 1)), mode="edge")
    dx = zp[:, 1:-1, 2:] - zp[:, 1:-1, :-2]
    dy = zp[:, 2:, 1:-1] - zp[:, :-2, 1:-1]
    return np.sqrt(dx * dx + dy * dy)


def dilate_reference(mask: np.ndarray, *, kernel_size: int) -> np.ndarray:
    """Square dilation of ``[V, H, W]`` bool masks, out-of-image pixels ignored (padded with False)."""
    r = (kernel_size - 1) // 2
    mask = np.asarray(mask, dtype=bool)
    v, h, w = mask.shape
    padded = np.zeros((v, h + 2 * r, w + 2 * r), dtype=bool)
    padded[:, r:r + h, r:r + w] = mask
    out = np.zeros_like(mask)
    for i in range(kernel_size):
        for j in range(kernel_size):
            out |= padded[:, i:i + h, j:j + w]
    return out


def ambiguity_mask_reference(depth: np.ndarray, *, tau_g=3.0, kernel_size=3, depth_range=(0.0, 100.0)):
    """``(mask O_d, boundary O_b, E)`` as numpy arrays for ``[V, H, W]`` depth."""
    e = gradient_magnitude_reference(depth, depth_range=depth_range)
    boundary = e >= tau_g
    return dilate_reference(boundary, kernel_size=kernel_size), boundary, e


def lift_segments_reference(depth, mask, Ks, viewmats, *, kappa_rel=0.1, kappa_abs=0.5, near_min=0.1) -> dict:
    """Per-pixel float64 lifting; returns numpy arrays keyed like ``RaySegments`` fields."""
    depth, mask = np.asarray(depth, np.float64), np.asarray(mask, bool)
    Ks, viewmats = np.asarray(Ks, np.float64), np.asarray(viewmats, np.float64)
    rows = {k: [] for k in ("p0", "p1", "origins", "dirs", "depth", "t_near", "t_far", "view_index",
                            "pixel_index")}
    v_count, h, w = depth.shape
    for v in range(v_count):
        k_inv = np.linalg.inv(Ks[v])
        c2w = np.linalg.inv(viewmats[v])
        for y in range(h):
            for x in range(w):
                d = depth[v, y, x]
                if not mask[v, y, x] or not d > near_min:
                    continue
                r = c2w[:3, :3] @ (k_inv @ np.array([x + 0.5, y + 0.5, 1.0]))
                o = c2w[:3, 3]
                delta = kappa_rel * d + kappa_abs
                near, far = max(d - delta, near_min), d + delta
                for key, value in (("p0", o + near * r), ("p1", o + far * r), ("origins", o), ("dirs", r),
                                   ("depth", d), ("t_near", near), ("t_far", far), ("view_index", v),
                                   ("pixel_index", y * w + x)):
                    rows[key].append(value)
    out = {k: np.array(vals) for k, vals in rows.items()}
    for key in ("p0", "p1", "origins", "dirs"):
        out[key] = out[key].reshape(-1, 3)
    return out


def sample_queries_reference(p0: torch.Tensor, p1: torch.Tensor, u_segment: torch.Tensor,
                             u_position: torch.Tensor, *, weighting: str = "length") -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse-CDF sampling with given uniforms: ``(positions [Q, 3] float64, segment_index [Q])``;
    ``weighting="pixel"`` gives every segment the same weight."""
    lengths = torch.linalg.vector_norm((p1 - p0).double(), dim=-1)
    if weighting == "pixel":
        lengths = torch.ones_like(lengths)
    cdf = torch.cumsum(lengths, 0)
    idx = torch.searchsorted(cdf, u_segment.double() * cdf[-1], right=True).clamp_max(len(cdf) - 1)
    t = u_position.double()[:, None]
    return p0.double()[idx] + t * (p1.double()[idx] - p0.double()[idx]), idx


def _pcg(x: np.ndarray) -> np.ndarray:
    """Warp's ``rand_pcg`` hash (Jarzynski and Olano 2020) on uint32 arrays."""
    with np.errstate(over="ignore"):
        b = (x.astype(np.uint32) * np.uint32(747796405) + np.uint32(2891336453)).astype(np.uint32)
        c = (((b >> ((b >> np.uint32(28)) + np.uint32(4))) ^ b) * np.uint32(277803737)).astype(np.uint32)
    return (c >> np.uint32(22)) ^ c


def _rand_init(seed, offset) -> np.ndarray:
    """Warp's ``rand_init(seed, offset)`` = pcg(seed + pcg(offset)), in uint32."""
    with np.errstate(over="ignore"):
        return _pcg(np.asarray(seed).astype(np.uint32) + _pcg(np.asarray(offset).astype(np.uint32)))


def race_candidates_reference(keys, rates, counts, seed: int) -> dict:
    """The ``race`` draw's candidates (``kernels.lifting.lift_race``) in numpy: per segment s and k < counts[s], the
    arrival time ``sum_{i<=k} -log(1 - u_{2i}) / rates[s]`` and the position ``u_{2k+1}``, where ``u_j`` is Warp's
    ``randf`` of ``rand_init(base_s, j)`` and ``base_s`` hashes (seed, keys[s] >> 31, keys[s] & (2^31 - 1)).

    Returns flat arrays in segment-major order: ``times`` float64, ``t`` float32, ``segment`` int64, ``last`` bool.
    """
    keys = np.asarray(keys, dtype=np.int64)
    base = _rand_init(_rand_init(seed, (keys >> 31).astype(np.uint32)), (keys & 0x7FFFFFFF).astype(np.uint32))
    out = {"times": [], "t": [], "segment": [], "last": []}
    for s, (b, rate, n) in enumerate(zip(base, np.asarray(rates, np.float64), np.asarray(counts))):
        j = np.arange(2 * int(n), dtype=np.uint32)
        u = (_pcg(_rand_init(b, j)) >> np.uint32(8)).astype(np.float64) / 16777216.0
        out["times"].append(np.cumsum(-np.log(1.0 - u[0::2])) / rate)
        out["t"].append(u[1::2].astype(np.float32))
        out["segment"].append(np.full(int(n), s))
        out["last"].append(np.arange(int(n)) == int(n) - 1)
    return {name: np.concatenate(parts) for name, parts in out.items()}
