"""lift_*: masked pixels -> world ray segments [p0, p1], and length-weighted query sampling on them (paper
"3D Uncertainty Subspace Lifting" and "Uncertainty-Aware Query Sampling").

Pure Warp; the torch boundary is ``focusgs_warp.ops.lifting`` / ``focusgs_warp.ops.sampling``. Nothing here is
differentiated (index compaction, binary search), so the module is compiled without adjoints.

Sampling: :func:`lift_sample` inverts the segments' CDF for each query (the ``cdf`` draw); :func:`lift_race`
makes each segment's Poisson-race candidates from hashes of (seed, view, pixel, index) (the ``race`` draw, whose
selection is a ``torch.topk`` in ``focusgs_warp.ops.sampling``).

Compaction is count + exclusive scan + scatter: :func:`lift_flag` marks lifted pixels, ``wp.utils.array_scan``
turns the flags into output slots, :func:`lift_segments` writes each lifted pixel to its slot. Slots follow
the row-major order of (view, row, column), so the output order is deterministic on every device.

Everything here is float32 (depth maps, cameras and segments), so the kernels are not generic; the camera frames
and the nine per-segment outputs travel as the ``LiftCameras`` and ``LiftSegments`` structs. Launchers: one per
kernel, ``<kernel>_launch``; :func:`lift_scan` is the one pipeline step (``wp.utils.array_scan``).
"""

from __future__ import annotations

import warp as wp

from focusgs_warp.kernels.generic import fill_struct

wp.set_module_options({"enable_backward": False})


@wp.struct
class LiftCameras:
    """Per view ``v``: ``K^-1``, ``R_c2w`` and ``t_c2w`` (the camera centre, world metres)."""

    k_inv: wp.array[wp.mat33]
    c2w_rot: wp.array[wp.mat33]
    c2w_trans: wp.array[wp.vec3]


@wp.struct
class LiftSegments:
    """One row per lifted pixel (the fields of ``focusgs_warp.ops.lifting.RaySegments``, int32 indices)."""

    p0: wp.array[wp.vec3]
    p1: wp.array[wp.vec3]
    origins: wp.array[wp.vec3]
    dirs: wp.array[wp.vec3]
    depth: wp.array[wp.float32]
    t_near: wp.array[wp.float32]
    t_far: wp.array[wp.float32]
    view_index: wp.array[wp.int32]
    pixel_index: wp.array[wp.int32]


@wp.kernel
def lift_flag(
    depth: wp.array3d[wp.float32],
    mask: wp.array3d[wp.bool],
    near_min: float,
    # outputs
    flags: wp.array[wp.int32],
):
    """flags[(v * H + y) * W + x] = 1 where the pixel is masked and its depth exceeds near_min."""
    v, y, x = wp.tid()
    h = depth.shape[1]
    w = depth.shape[2]
    lifted = int(0)
    if mask[v, y, x] and depth[v, y, x] > near_min:
        lifted = 1
    flags[(v * h + y) * w + x] = lifted


@wp.kernel
def lift_segments(
    depth: wp.array3d[wp.float32],
    flags: wp.array[wp.int32],
    slots: wp.array[wp.int32],
    cams: LiftCameras,
    kappa_rel: float,
    kappa_abs: float,
    near_min: float,
    # outputs
    out: LiftSegments,
):
    """Segment of each flagged pixel: r = R_c2w K^-1 [x+0.5, y+0.5, 1], o = t_c2w, depths d -/+ Delta."""
    v, y, x = wp.tid()
    h = depth.shape[1]
    w = depth.shape[2]
    flat = (v * h + y) * w + x
    if flags[flat] == 0:
        return
    s = slots[flat]
    d = depth[v, y, x]
    delta = kappa_rel * d + kappa_abs
    near = wp.max(d - delta, near_min)
    far = d + delta
    r = cams.c2w_rot[v] * (cams.k_inv[v] * wp.vec3(float(x) + 0.5, float(y) + 0.5, 1.0))
    o = cams.c2w_trans[v]
    out.p0[s] = o + near * r
    out.p1[s] = o + far * r
    out.origins[s] = o
    out.dirs[s] = r
    out.depth[s] = d
    out.t_near[s] = near
    out.t_far[s] = far
    out.view_index[s] = v
    out.pixel_index[s] = y * w + x


@wp.func
def lift_search(cdf: wp.array[wp.float64], value: wp.float64) -> int:
    """Smallest i with cdf[i] > value (cdf non-decreasing); the last index if none is."""
    lo = int(0)
    hi = cdf.shape[0] - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if cdf[mid] > value:
            hi = mid
        else:
            lo = mid + 1
    return lo


@wp.kernel
def lift_sample(
    cdf: wp.array[wp.float64],
    p0: wp.array[wp.vec3],
    p1: wp.array[wp.vec3],
    u_segment: wp.array[wp.float64],
    u_position: wp.array[wp.float64],
    # outputs
    positions: wp.array[wp.vec3],
    segment_index: wp.array[wp.int32],
    t: wp.array[wp.float32],
):
    """Query q: segment = first i with cdf[i] > u_segment[q] * total, position p0 + t (p1 - p0), t = u_position."""
    q = wp.tid()
    total = cdf[cdf.shape[0] - 1]
    i = lift_search(cdf, u_segment[q] * total)
    tq = wp.float32(u_position[q])
    a = p0[i]
    positions[q] = a + tq * (p1[i] - a)
    segment_index[q] = i
    t[q] = tq


@wp.func
def lift_race_uniform(base: wp.uint32, j: int) -> float:
    """The ``j``-th float32 uniform in [0, 1) of the stream ``base``: a hash of (base, j), not a chain, so it does
    not depend on how many were drawn before (``rand_init`` hashes its offset, a bijection of uint32)."""
    state = wp.rand_init(wp.int32(base), j)
    return wp.randf(state)


@wp.kernel
def lift_race(
    keys: wp.array[wp.int64],
    rates: wp.array[wp.float64],
    slots: wp.array[wp.int32],
    counts: wp.array[wp.int32],
    seed: int,
    # outputs
    times: wp.array[wp.float64],
    u_position: wp.array[wp.float32],
    segment: wp.array[wp.int32],
    last: wp.array[wp.int8],
):
    """Segment s: the first ``counts[s]`` arrivals of a Poisson process of rate ``rates[s]``, keyed by
    ``(seed, keys[s])`` alone, so a segment's arrivals do not depend on the other segments.

    Candidate ``slots[s] + k``: arrival time ``sum_{i<=k} E_i / rate`` (E_i = -log(1 - u), Exp(1)), a uniform
    position ``t`` on the segment, the segment index, and whether it is the segment's last candidate.
    """
    s = wp.tid()
    key = keys[s]
    base = wp.rand_init(wp.int32(wp.rand_init(seed, wp.int32(key >> wp.int64(31)))),
                        wp.int32(key & wp.int64(2147483647)))
    g = wp.float64(0.0)
    n = counts[s]
    for k in range(n):
        u = lift_race_uniform(base, 2 * k)
        g = g - wp.log(wp.float64(1.0) - wp.float64(u))
        c = slots[s] + k
        times[c] = g / rates[s]
        u_position[c] = lift_race_uniform(base, 2 * k + 1)
        segment[c] = s
        last[c] = wp.where(k == n - 1, wp.int8(1), wp.int8(0))


def lift_cameras(k_inv: wp.array, c2w_rot: wp.array, c2w_trans: wp.array) -> LiftCameras:
    """``LiftCameras`` of ``[V]`` mat33, mat33 and vec3 arrays."""
    return fill_struct(LiftCameras, k_inv=k_inv, c2w_rot=c2w_rot, c2w_trans=c2w_trans)


def lift_segments_out(**arrays: wp.array) -> LiftSegments:
    """``LiftSegments`` of its nine arrays, by field name (``p0=..., pixel_index=...``)."""
    missing = set(LiftSegments.vars) - set(arrays)
    if missing:
        raise TypeError(f"lift_segments_out: missing {sorted(missing)}")
    return fill_struct(LiftSegments, **arrays)


def lift_flag_launch(depth: wp.array, mask: wp.array, near_min: float, flags: wp.array) -> None:
    """Launch :func:`lift_flag` over ``depth``'s [V, H, W] grid."""
    if depth.size:
        wp.launch(lift_flag, dim=depth.shape, inputs=[depth, mask, float(near_min)], outputs=[flags],
                  device=depth.device)


def lift_scan(flags: wp.array, slots: wp.array) -> None:
    """Exclusive prefix sum of the int32 ``flags`` into ``slots`` (the output slot of each lifted pixel)."""
    wp.utils.array_scan(flags, slots, inclusive=False)


def lift_segments_launch(depth: wp.array, flags: wp.array, slots: wp.array, cams: LiftCameras, kappa_rel: float,
                         kappa_abs: float, near_min: float, out: LiftSegments) -> None:
    """Launch :func:`lift_segments` over ``depth``'s [V, H, W] grid; flagged pixels write their slot of ``out``."""
    if depth.size:
        wp.launch(lift_segments, dim=depth.shape,
                  inputs=[depth, flags, slots, cams, float(kappa_rel), float(kappa_abs), float(near_min)],
                  outputs=[out], device=depth.device)


def lift_sample_launch(cdf, p0, p1, u_segment, u_position, positions, segment_index, t) -> None:
    """Launch :func:`lift_sample` with one thread per query."""
    if u_segment.shape[0]:
        wp.launch(lift_sample, dim=u_segment.shape[0], inputs=[cdf, p0, p1, u_segment, u_position],
                  outputs=[positions, segment_index, t], device=cdf.device)


def lift_race_launch(keys, rates, slots, counts, seed: int, times, u_position, segment, last) -> None:
    """Launch :func:`lift_race` with one thread per segment."""
    if keys.shape[0]:
        wp.launch(lift_race, dim=keys.shape[0], inputs=[keys, rates, slots, counts, int(seed)],
                  outputs=[times, u_position, segment, last], device=keys.device)
