"""EWA projection of 3D Gaussians into every view, forward and hand-written backward.

One thread per (view, Gaussian) pair, flattened as ``pair = v * N + n``. Conventions follow gsplat
(docs/conventions.md): quaternions wxyz normalised here, linear scales, world-to-camera ``viewmats``,
pixel-space ``Ks``, camera-z depth, ``eps2d`` px^2 added to the 2D covariance, x/z and y/z clamped to
1.3x the half field of view inside the Jacobian only.

A pair is culled (``extents = 0``) when its depth is outside ``[near, far]``, its 2D covariance is not
positive definite, or its opacity is below 1/255; and when its inputs are undefined (a non-finite
value, a zero quaternion, a negative scale, fx or fy <= 0, a singular view rotation), so that bad
values never reach the binning (a NaN centre would otherwise cover every tile) and get zero gradients.
The extent is opacity-aware and exact for the alpha >= 1/255 cut-off used by compositing: ``k = sqrt(2 ln(255 o))`` standard deviations per axis.

Kernels are generic over float32 / float64 (``kernels.generic``); the parameter packs ``RasterCamera``,
``RasterGaussians`` and ``RasterSplats`` exist once per float type (``RasterSplats[wp.float32]``).
"""

from typing import Any

import warp as wp

from focusgs_warp.kernels.generic import (fill_struct, float_struct, mat, overload_floats, quat_to_rotmat,
                                          quat_to_rotmat_vjp, vec)

wp.set_module_options({"enable_backward": False})

ALPHA_MIN = 1.0 / 255.0  # smallest alpha that is composited (also culls faint Gaussians here)

RasterCamera = float_struct("RasterCamera", __name__, lambda s: {
    "viewmats": wp.array(dtype=mat(4, 4, s)),  # [V] world-to-camera
    "Ks": wp.array(dtype=mat(3, 3, s)),  # [V] intrinsics, pixels
    "width": int,
    "height": int,
    "near": s,  # metres
    "far": s,
    "eps2d": s,  # px^2 added to the 2D covariance
})
RasterGaussians = float_struct("RasterGaussians", __name__, lambda s: {
    "means": wp.array(dtype=vec(3, s)),  # [N] world metres
    "quats": wp.array(dtype=vec(4, s)),  # [N] wxyz, not necessarily normalised
    "scales": wp.array(dtype=vec(3, s)),  # [N] linear
    "opacities": wp.array(dtype=s),  # [N] post-sigmoid
})
RasterSplats = float_struct("RasterSplats", __name__, lambda s: {
    "means2d": wp.array(dtype=vec(2, s)),  # [V*N] pixels
    "conics": wp.array(dtype=vec(3, s)),  # [V*N] upper triangle of the inverse 2D covariance
    "depths": wp.array(dtype=s),  # [V*N] camera z, metres
})


@wp.func
def raster_pair_index(pair: int, n_gaussians: int):
    """(view or image, Gaussian) of the flattened ``pair = v * N + n``."""
    v = pair // n_gaussians
    return v, pair - v * n_gaussians


@wp.func
def raster_sigma(c: Any, dx: Any, dy: Any):
    """The Gaussian's exponent ``0.5 d^T conic d`` at offset ``d = (dx, dy)`` from its centre, conic (a, b, c)."""
    return type(dx)(0.5) * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy


@wp.func
def raster_cutoff_level(o: Any):
    """``ln(255 o)``: the exponent at which ``o exp(-sigma)`` falls to ``ALPHA_MIN``, the compositing cut-off."""
    return wp.log(type(o)(255.0) * o)


@wp.func
def raster_view_rotation(m: Any):
    return wp.matrix(m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2], shape=(3, 3))


@wp.func
def raster_to_camera(m: Any, x: Any):
    """Camera-frame point of world point ``x`` under world-to-camera ``m``."""
    return raster_view_rotation(m) * x + wp.vector(m[0, 3], m[1, 3], m[2, 3])


@wp.func
def raster_pair_in_camera(pair: int, cam: Any, gaussians: Any):
    """(view, Gaussian, view rotation W, camera-frame mean) of ``pair`` (the prelude of both kernels)."""
    v, n = raster_pair_index(pair, gaussians.means.shape[0])
    vm = cam.viewmats[v]
    return v, n, raster_view_rotation(vm), raster_to_camera(vm, gaussians.means[n])


@wp.func
def raster_clip_limits(K: Any, width: int, height: int):
    # (lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg) on x/z and y/z, as gsplat's persp_proj
    fx = K[0, 0]
    fy = K[1, 1]
    cx = K[0, 2]
    cy = K[1, 2]
    w = type(fx)(width)
    h = type(fx)(height)
    tan_x = type(fx)(0.5) * w / fx
    tan_y = type(fx)(0.5) * h / fy
    return wp.vector(
        (w - cx) / fx + type(fx)(0.3) * tan_x,
        cx / fx + type(fx)(0.3) * tan_x,
        (h - cy) / fy + type(fx)(0.3) * tan_y,
        cy / fy + type(fx)(0.3) * tan_y,
    )


@wp.func
def raster_jacobian(K: Any, p: Any, lim: Any):
    fx = K[0, 0]
    fy = K[1, 1]
    zero = type(fx)(0.0)
    rz = type(fx)(1.0) / p[2]
    tx = p[2] * wp.min(lim[0], wp.max(-lim[1], p[0] * rz))
    ty = p[2] * wp.min(lim[2], wp.max(-lim[3], p[1] * rz))
    return wp.matrix(fx * rz, zero, -fx * tx * rz * rz, zero, fy * rz, -fy * ty * rz * rz, shape=(2, 3))


@wp.func
def raster_cov2d(J: Any, cov_c: Any, eps2d: Any):
    """2D covariance ``J cov_c J^T + eps2d I``."""
    zero = type(eps2d)(0.0)
    return J * cov_c * wp.transpose(J) + wp.matrix(eps2d, zero, zero, eps2d, shape=(2, 2))


@wp.func
def raster_cov_camera(W: Any, M: Any):
    """Camera-frame 3D covariance ``W (M M^T) W^T``."""
    return W * (M * wp.transpose(M)) * wp.transpose(W)


@wp.func
def raster_quat_normalize_vjp(qraw: Any, q: Any, g: Any):
    return (g - q * wp.dot(q, g)) / wp.length(qraw)


@wp.func
def raster_inputs_defined(qraw: Any, s3: Any, K: Any, W: Any) -> bool:
    """False for a zero / non-finite quaternion, a negative or non-finite scale, fx or fy <= 0, a singular W."""
    zero = type(K[0, 0])(0.0)
    if not (wp.dot(qraw, qraw) > zero) or not wp.isfinite(qraw) or not wp.isfinite(s3):
        return False
    if not (s3[0] >= zero and s3[1] >= zero and s3[2] >= zero):
        return False
    if not (K[0, 0] > zero and K[1, 1] > zero) or not wp.isfinite(K):
        return False
    return wp.abs(wp.determinant(W)) > type(zero)(1.0e-6)


@wp.kernel
def raster_project_fwd(
    cam: Any,
    gaussians: Any,
    # outputs
    splats: Any,
    extents: wp.array(dtype=Any),
):
    pair = wp.tid()
    v, n, W, p = raster_pair_in_camera(pair, cam, gaussians)
    splats.depths[pair] = p[2]
    o = gaussians.opacities[n]
    # NaN fails every comparison, so "not (o >= min)" also culls a NaN opacity
    if not (p[2] >= cam.near and p[2] <= cam.far and o >= type(o)(ALPHA_MIN)) or not wp.isfinite(p):
        return
    qraw = gaussians.quats[n]
    s3 = gaussians.scales[n]
    K = cam.Ks[v]
    # undefined inputs are culled, not rendered (the validating path rejects them instead)
    if not raster_inputs_defined(qraw, s3, K, W):
        return
    M = quat_to_rotmat(wp.normalize(qraw)) * wp.diag(s3)
    J = raster_jacobian(K, p, raster_clip_limits(K, cam.width, cam.height))
    cov = raster_cov2d(J, raster_cov_camera(W, M), cam.eps2d)
    det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
    if not (det > type(o)(0.0)):
        return
    rz = type(o)(1.0) / p[2]
    m2 = wp.vector(K[0, 0] * p[0] * rz + K[0, 2], K[1, 1] * p[1] * rz + K[1, 2])
    k = wp.sqrt(type(o)(2.0) * raster_cutoff_level(o))
    e2 = wp.vector(k * wp.sqrt(cov[0, 0]), k * wp.sqrt(cov[1, 1]))
    if not (wp.isfinite(m2) and wp.isfinite(e2)):
        return
    splats.means2d[pair] = m2
    splats.conics[pair] = wp.vector(cov[1, 1] / det, -cov[0, 1] / det, cov[0, 0] / det)
    extents[pair] = e2


@wp.func
def raster_jacobian_vjp(K: Any, p: Any, lim: Any, adj_J: Any):
    """Cotangent of the camera point ``p`` from the Jacobian's cotangent ``adj_J`` (clamps included)."""
    fx = K[0, 0]
    fy = K[1, 1]
    rz = type(fx)(1.0) / p[2]
    rz2 = rz * rz
    rz3 = rz2 * rz
    tx = p[2] * wp.min(lim[0], wp.max(-lim[1], p[0] * rz))
    ty = p[2] * wp.min(lim[2], wp.max(-lim[3], p[1] * rz))
    ax = type(fx)(0.0)
    ay = type(fx)(0.0)
    az = -fx * rz2 * adj_J[0, 0] - fy * rz2 * adj_J[1, 1]
    az = az + type(fx)(2.0) * fx * tx * rz3 * adj_J[0, 2] + type(fx)(2.0) * fy * ty * rz3 * adj_J[1, 2]
    xr = p[0] * rz
    if xr <= lim[0] and xr >= -lim[1]:
        ax = -fx * rz2 * adj_J[0, 2]
    else:
        az = az - fx * rz3 * adj_J[0, 2] * tx
    yr = p[1] * rz
    if yr <= lim[2] and yr >= -lim[3]:
        ay = -fy * rz2 * adj_J[1, 2]
    else:
        az = az - fy * rz3 * adj_J[1, 2] * ty
    return wp.vector(ax, ay, az)


@wp.kernel
def raster_project_bwd(
    cam: Any,
    gaussians: Any,
    extents: wp.array(dtype=Any),
    adj_splats: Any,
    # outputs
    adj_means: wp.array(dtype=Any),
    adj_quats: wp.array(dtype=Any),
    adj_scales: wp.array(dtype=Any),
):
    pair = wp.tid()
    v, n, W, p = raster_pair_in_camera(pair, cam, gaussians)
    zero = type(p[0])(0.0)
    # depth is an output for every pair (culled ones included)
    adj_p = wp.vector(zero, zero, adj_splats.depths[pair])
    if extents[pair][0] > zero:
        K = cam.Ks[v]
        fx = K[0, 0]
        fy = K[1, 1]
        lim = raster_clip_limits(K, cam.width, cam.height)
        qraw = gaussians.quats[n]
        q = wp.normalize(qraw)
        R = quat_to_rotmat(q)
        s = gaussians.scales[n]
        M = R * wp.diag(s)
        cov_c = raster_cov_camera(W, M)
        J = raster_jacobian(K, p, lim)
        cov = raster_cov2d(J, cov_c, cam.eps2d)
        det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
        conic = wp.matrix(cov[1, 1] / det, -cov[0, 1] / det, -cov[1, 0] / det, cov[0, 0] / det, shape=(2, 2))
        g = adj_splats.conics[pair]
        half = type(zero)(0.5)
        adj_conic = wp.matrix(g[0], half * g[1], half * g[1], g[2], shape=(2, 2))
        adj_cov = -(conic * adj_conic * conic)
        # mean2d = (fx x / z + cx, fy y / z + cy)
        rz = type(zero)(1.0) / p[2]
        rz2 = rz * rz
        gm = adj_splats.means2d[pair]
        adj_p = adj_p + wp.vector(fx * rz * gm[0], fy * rz * gm[1], -(fx * p[0] * gm[0] + fy * p[1] * gm[1]) * rz2)
        # cov = J cov_c J^T
        adj_J = adj_cov * J * wp.transpose(cov_c) + wp.transpose(adj_cov) * J * cov_c
        adj_cov_c = wp.transpose(J) * adj_cov * J
        adj_p = adj_p + raster_jacobian_vjp(K, p, lim, adj_J)
        # cov_c = W Sigma W^T, Sigma = M M^T, M = R S
        adj_sigma = wp.transpose(W) * adj_cov_c * W
        adj_M = (adj_sigma + wp.transpose(adj_sigma)) * M
        adj_R = adj_M * wp.diag(s)
        RtM = wp.transpose(R) * adj_M
        wp.atomic_add(adj_scales, n, wp.vector(RtM[0, 0], RtM[1, 1], RtM[2, 2]))
        wp.atomic_add(adj_quats, n, raster_quat_normalize_vjp(qraw, q, quat_to_rotmat_vjp(q, adj_R)))
    wp.atomic_add(adj_means, n, wp.transpose(W) * adj_p)


overload_floats(raster_project_fwd, lambda s: {
    "cam": RasterCamera[s], "gaussians": RasterGaussians[s], "splats": RasterSplats[s],
    "extents": wp.array(dtype=vec(2, s))})
overload_floats(raster_project_bwd, lambda s: {
    "cam": RasterCamera[s], "gaussians": RasterGaussians[s], "extents": wp.array(dtype=vec(2, s)),
    "adj_splats": RasterSplats[s], "adj_means": wp.array(dtype=vec(3, s)),
    "adj_quats": wp.array(dtype=vec(4, s)), "adj_scales": wp.array(dtype=vec(3, s))})


# ---------------------------------------------------------------------------------------------------------
# Parameter packs and launchers (one per kernel: ``<kernel>_launch``); arrays on one device, contiguous
# ---------------------------------------------------------------------------------------------------------
def raster_camera(viewmats: wp.array, Ks: wp.array, *, width: int, height: int, near: float, far: float,
                  eps2d: float):
    """``RasterCamera`` of ``viewmats [V] mat44`` and ``Ks [V] mat33`` (their float type), image ``width x height``."""
    s = viewmats.dtype._wp_scalar_type_
    return fill_struct(RasterCamera[s], viewmats=viewmats, Ks=Ks, width=int(width), height=int(height),
                       near=s(near), far=s(far), eps2d=s(eps2d))


def raster_gaussians(means: wp.array, quats: wp.array, scales: wp.array, opacities: wp.array):
    """``RasterGaussians`` of ``means [N] vec3``, ``quats [N] vec4``, ``scales [N] vec3``, ``opacities [N]``."""
    s = means.dtype._wp_scalar_type_
    return fill_struct(RasterGaussians[s], means=means, quats=quats, scales=scales, opacities=opacities)


def raster_splats(means2d: wp.array, conics: wp.array, depths: wp.array):
    """``RasterSplats`` of ``means2d [V*N] vec2``, ``conics [V*N] vec3``, ``depths [V*N]`` (or their cotangents)."""
    return fill_struct(RasterSplats[depths.dtype], means2d=means2d, conics=conics, depths=depths)


def raster_project_fwd_launch(cam, gaussians, splats, extents: wp.array) -> None:
    """Project every (view, Gaussian) pair into ``splats`` / ``extents`` [V*N] (zero-initialised)."""
    dim = cam.viewmats.shape[0] * gaussians.means.shape[0]
    if dim:
        wp.launch(raster_project_fwd, dim=dim, inputs=[cam, gaussians], outputs=[splats, extents],
                  device=extents.device)


def raster_project_bwd_launch(cam, gaussians, extents: wp.array, adj_splats, adj_means: wp.array,
                              adj_quats: wp.array, adj_scales: wp.array) -> None:
    """Accumulate the projection's vector-Jacobian product into zero-initialised ``adj_*`` [N] arrays."""
    dim = cam.viewmats.shape[0] * gaussians.means.shape[0]
    if dim:
        wp.launch(raster_project_bwd, dim=dim, inputs=[cam, gaussians, extents, adj_splats],
                  outputs=[adj_means, adj_quats, adj_scales], device=adj_means.device)
