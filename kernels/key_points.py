"""Gaussian key points projected into every view: the deformable attention's key points and their projection.

Pure Warp (never imports torch); the autograd wrapper is ``focusgs_warp.ops.key_points``, the torch twin
``gaussian_key_points`` + ``project_to_unit`` of ``focusgs_warp.model.deformable_attention``, with its semantics:

    l_p      = the 7 fixed offsets (centre, +-fix_scale e_x, +-fix_scale e_y, +-fix_scale e_z, in that order),
               then the learned ones ``learned[q, p - 7]``, in units of the query's scales
    x_qp     = mean_q + R(quat_q / max(|quat_q|, 1e-12)) (l_p * scale_q)                    (world, metres)
    c        = R_v x_qp + t_v, z = c_z, zs = z if z > eps else eps                          (camera v, OpenCV)
    uvn      = ((fx c_x / zs + cx) / W, (fy c_y / zs + cy) / H)
    mask     = z > eps and 0 < uvn_x < 1 and 0 < uvn_y < 1                                   (strict)

as ``geometry.project_points`` (which reads fx, fy, cx, cy of ``Ks`` and no skew) and ``F.normalize``. A point
behind a camera (z <= eps) is divided by eps, not by its depth: its uvn is finite but meaningless, and its gradient
is that of the constant eps (none through z), as the twin's ``torch.where`` gives.

Layout: ``means``, ``scales`` [Q] vec3, ``quats_wxyz`` [Q] vec4 (w, x, y, z; not normalised), ``learned [Q, P_l]``
vec3 (P_l = 0: fixed points only), ``Ks [V]`` mat33, ``viewmats [V]`` mat44 (world -> camera), outputs
``uvn [V, Q, P]`` vec2 and ``mask [V, Q, P]`` bool with P = 7 + P_l, the twin's layout.

Threads: the forward runs one per (q, p) (Q P = 0.2-0.8 M at Q 15k-60k, P 13) and projects its point into all V
views. The backward runs one per query: it sums the gradients of its P points over the views in registers and
writes the query's mean, scale and quaternion gradients once (no atomics, so the same rounding on every device and
run); per (q, p) threads would need 3 x 10 float atomics per point into the query's rows.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from focusgs_warp.kernels.generic import (fill_struct, float_struct, mat, overload_floats, quat_to_rotmat,
                                          quat_to_rotmat_vjp, vec)

wp.set_module_options({"enable_backward": False})

NUM_FIXED = 7
"""Fixed key points per query: the centre, then +- fix_scale along the local x, y and z axes."""

NORMALIZE_EPS = 1e-12
"""``F.normalize``'s default eps: a quaternion is divided by max(|q|, NORMALIZE_EPS)."""

KeyPointOptions = float_struct("KeyPointOptions", __name__, lambda s: {
    "fix_scale": s,  # fixed offsets at +- fix_scale (units of scale)
    "eps": s,  # camera z <= eps [m]: behind the camera (masked, divided by eps)
    "width": s,  # image size the Ks refer to, pixels
    "height": s,
})


@wp.func
def key_points_local(learned: wp.array2d(dtype=Any), q: int, p: int, fix_scale: Any):
    """Local offset l_p of query q: fixed ones for p < 7 (centre, +x, -x, +y, -y, +z, -z), then learned[q, p - 7]."""
    zero = type(fix_scale)(0.0)
    if p >= NUM_FIXED:
        return learned[q, p - NUM_FIXED]
    out = wp.vector(zero, zero, zero)
    if p > 0:
        axis = (p - 1) // 2
        if p % 2 == 1:
            out[axis] = fix_scale
        else:
            out[axis] = -fix_scale
    return out


@wp.func
def key_points_unit_quat(quat: Any):
    """(quat / max(|quat|, 1e-12), |quat|), F.normalize's normalisation."""
    n = wp.length(quat)
    return quat / wp.max(n, type(n)(NORMALIZE_EPS)), n


@wp.func
def key_points_camera(viewmat: Any, point: Any):
    """Camera coordinates R_v point + t_v of a world point (viewmat: world -> camera 4x4)."""
    return wp.vector(viewmat[0, 0] * point[0] + viewmat[0, 1] * point[1] + viewmat[0, 2] * point[2] + viewmat[0, 3],
                     viewmat[1, 0] * point[0] + viewmat[1, 1] * point[1] + viewmat[1, 2] * point[2] + viewmat[1, 3],
                     viewmat[2, 0] * point[0] + viewmat[2, 1] * point[1] + viewmat[2, 2] * point[2] + viewmat[2, 3])


@wp.func
def key_points_depth(z: Any, eps: Any):
    """(the depth divided by, in front?): z when z > eps, else eps (project_points' clamp)."""
    if z > eps:
        return z, True
    return eps, False


@wp.kernel
def key_points_fwd(
    means: wp.array(dtype=Any),
    scales: wp.array(dtype=Any),
    quats_wxyz: wp.array(dtype=Any),
    learned: wp.array2d(dtype=Any),
    Ks: wp.array(dtype=Any),
    viewmats: wp.array(dtype=Any),
    options: Any,
    # outputs
    uvn: wp.array3d(dtype=Any),
    mask: wp.array3d(dtype=wp.bool),
):
    """uvn and mask of key point p of query q in every view; thread (q, p)."""
    q, p = wp.tid()
    qn, _n = key_points_unit_quat(quats_wxyz[q])
    local = wp.cw_mul(key_points_local(learned, q, p, options.fix_scale), scales[q])
    point = means[q] + quat_to_rotmat(qn) * local
    zero = type(options.eps)(0.0)
    one = type(options.eps)(1.0)
    for v in range(viewmats.shape[0]):
        K = Ks[v]
        c = key_points_camera(viewmats[v], point)
        zs, front = key_points_depth(c[2], options.eps)
        u = (K[0, 0] * c[0] / zs + K[0, 2]) / options.width
        w = (K[1, 1] * c[1] / zs + K[1, 2]) / options.height
        uvn[v, q, p] = wp.vector(u, w)
        mask[v, q, p] = front and u > zero and u < one and w > zero and w < one


@wp.kernel
def key_points_bwd(
    means: wp.array(dtype=Any),
    scales: wp.array(dtype=Any),
    quats_wxyz: wp.array(dtype=Any),
    learned: wp.array2d(dtype=Any),
    Ks: wp.array(dtype=Any),
    viewmats: wp.array(dtype=Any),
    options: Any,
    adj_uvn: wp.array3d(dtype=Any),
    # outputs (written in full)
    adj_means: wp.array(dtype=Any),
    adj_scales: wp.array(dtype=Any),
    adj_quats_wxyz: wp.array(dtype=Any),
    adj_learned: wp.array2d(dtype=Any),
):
    """Gradients of one query's mean, scale, quaternion and learned offsets from adj_uvn; thread q."""
    q = wp.tid()
    quat = quats_wxyz[q]
    qn, n = key_points_unit_quat(quat)
    R = quat_to_rotmat(qn)
    scale = scales[q]
    mean = means[q]
    zero = type(options.eps)(0.0)
    adj_mean = wp.vector(zero, zero, zero)
    adj_scale = wp.vector(zero, zero, zero)
    adj_R = R * zero  # sum over points of adj_point (l_p * scale)^T
    for p in range(NUM_FIXED + learned.shape[1]):
        l = key_points_local(learned, q, p, options.fix_scale)
        local = wp.cw_mul(l, scale)
        point = mean + R * local
        adj_point = wp.vector(zero, zero, zero)
        for v in range(viewmats.shape[0]):
            K = Ks[v]
            M = viewmats[v]
            c = key_points_camera(M, point)
            zs, front = key_points_depth(c[2], options.eps)
            g = adj_uvn[v, q, p]
            a_u = g[0] / options.width
            a_v = g[1] / options.height
            adj_c = wp.vector(a_u * K[0, 0] / zs, a_v * K[1, 1] / zs, zero)
            if front:  # z only reaches uvn through zs = z in front (a constant eps behind)
                adj_c[2] = -(a_u * K[0, 0] * c[0] + a_v * K[1, 1] * c[1]) / (zs * zs)
            adj_point += wp.vector(M[0, 0] * adj_c[0] + M[1, 0] * adj_c[1] + M[2, 0] * adj_c[2],
                                   M[0, 1] * adj_c[0] + M[1, 1] * adj_c[1] + M[2, 1] * adj_c[2],
                                   M[0, 2] * adj_c[0] + M[1, 2] * adj_c[1] + M[2, 2] * adj_c[2])
        adj_mean += adj_point
        adj_local = wp.transpose(R) * adj_point
        adj_scale += wp.cw_mul(adj_local, l)
        adj_R += wp.outer(adj_point, local)
        if p >= NUM_FIXED:
            adj_learned[q, p - NUM_FIXED] = wp.cw_mul(adj_local, scale)
    adj_qn = quat_to_rotmat_vjp(qn, adj_R)
    if n >= type(n)(NORMALIZE_EPS):  # d(q / |q|) = (I - qn qn^T) / |q|
        adj_quat = (adj_qn - qn * wp.dot(qn, adj_qn)) / n
    else:  # q / eps: a constant denominator
        adj_quat = adj_qn / type(n)(NORMALIZE_EPS)
    adj_means[q] = adj_mean
    adj_scales[q] = adj_scale
    adj_quats_wxyz[q] = adj_quat


def _a(dtype, ndim: int = 1):
    return wp.array(dtype=dtype, ndim=ndim)


def _inputs(s) -> dict:
    return {"means": _a(vec(3, s)), "scales": _a(vec(3, s)), "quats_wxyz": _a(vec(4, s)),
            "learned": _a(vec(3, s), 2), "Ks": _a(mat(3, 3, s)), "viewmats": _a(mat(4, 4, s)),
            "options": KeyPointOptions[s]}


overload_floats(key_points_fwd, lambda s: {**_inputs(s), "uvn": _a(vec(2, s), 3)})
overload_floats(key_points_bwd, lambda s: {**_inputs(s), "adj_uvn": _a(vec(2, s), 3), "adj_means": _a(vec(3, s)),
                                           "adj_scales": _a(vec(3, s)), "adj_quats_wxyz": _a(vec(4, s)),
                                           "adj_learned": _a(vec(3, s), 2)})


# ---------------------------------------------------------------------------------------------------------
# Builders and launchers (one per kernel, ``<kernel>_launch``): caller-allocated, contiguous arrays on one device.
# ---------------------------------------------------------------------------------------------------------
def key_point_options(*, fix_scale: float, eps: float, image_size: tuple[int, int], scalar) -> "KeyPointOptions":
    """``KeyPointOptions[scalar]`` of fix_scale, eps [m] and ``image_size`` (H, W) pixels."""
    height, width = image_size
    return fill_struct(KeyPointOptions[scalar], fix_scale=scalar(fix_scale), eps=scalar(eps), width=scalar(width),
                       height=scalar(height))


def key_points_fwd_launch(means: wp.array, scales: wp.array, quats_wxyz: wp.array, learned: wp.array, Ks: wp.array,
                          viewmats: wp.array, options, uvn: wp.array, mask: wp.array) -> None:
    """uvn [V, Q, P] (vec2) and mask [V, Q, P] (bool) of ``means``, ``scales`` [Q] vec3, ``quats_wxyz`` [Q] vec4,
    ``learned [Q, P - 7]`` vec3, ``Ks [V]`` mat33, ``viewmats [V]`` mat44."""
    V, Q, P = uvn.shape
    if V and Q:
        wp.launch(key_points_fwd, dim=(Q, P), inputs=[means, scales, quats_wxyz, learned, Ks, viewmats, options],
                  outputs=[uvn, mask], device=uvn.device)


def key_points_bwd_launch(means: wp.array, scales: wp.array, quats_wxyz: wp.array, learned: wp.array, Ks: wp.array,
                          viewmats: wp.array, options, adj_uvn: wp.array, adj_means: wp.array, adj_scales: wp.array,
                          adj_quats_wxyz: wp.array, adj_learned: wp.array) -> None:
    """adj_means, adj_scales [Q] vec3, adj_quats_wxyz [Q] vec4, adj_learned [Q, P - 7] vec3 of ``adj_uvn [V, Q, P]``
    (vec2), each written in full (zeros when V = 0)."""
    if means.shape[0]:
        wp.launch(key_points_bwd, dim=means.shape[0],
                  inputs=[means, scales, quats_wxyz, learned, Ks, viewmats, options, adj_uvn],
                  outputs=[adj_means, adj_scales, adj_quats_wxyz, adj_learned], device=means.device)
