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
"""

from types import SimpleNamespace

import warp as wp

wp.set_module_options({"enable_backward": False})

ALPHA_MIN = 1.0 / 255.0

def _build(scalar):
    vec2 = wp.types.vector(2, scalar)
    vec3 = wp.types.vector(3, scalar)
    vec4 = wp.types.vector(4, scalar)
    mat22 = wp.types.matrix((2, 2), scalar)
    mat23 = wp.types.matrix((2, 3), scalar)
    mat33 = wp.types.matrix((3, 3), scalar)
    mat44 = wp.types.matrix((4, 4), scalar)

    @wp.func
    def quat_to_rotmat(q: vec4) -> mat33:
        # q = (w, x, y, z), already normalised
        w = q[0]
        x = q[1]
        y = q[2]
        z = q[3]
        one = scalar(1.0)
        two = scalar(2.0)
        return mat33(
            one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
            two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
            two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y),
        )

    @wp.func
    def view_rotation(m: mat44) -> mat33:
        return mat33(m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2])

    @wp.func
    def clip_limits(K: mat33, width: int, height: int) -> vec4:
        # (lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg) on x/z and y/z, as gsplat's persp_proj
        fx = K[0, 0]
        fy = K[1, 1]
        cx = K[0, 2]
        cy = K[1, 2]
        w = scalar(width)
        h = scalar(height)
        tan_x = scalar(0.5) * w / fx
        tan_y = scalar(0.5) * h / fy
        return vec4(
            (w - cx) / fx + scalar(0.3) * tan_x,
            cx / fx + scalar(0.3) * tan_x,
            (h - cy) / fy + scalar(0.3) * tan_y,
            cy / fy + scalar(0.3) * tan_y,
        )

    @wp.func
    def jacobian(K: mat33, p: vec3, lim: vec4) -> mat23:
        fx = K[0, 0]
        fy = K[1, 1]
        rz = scalar(1.0) / p[2]
        tx = p[2] * wp.min(lim[0], wp.max(-lim[1], p[0] * rz))
        ty = p[2] * wp.min(lim[2], wp.max(-lim[3], p[1] * rz))
        return mat23(fx * rz, scalar(0.0), -fx * tx * rz * rz, scalar(0.0), fy * rz, -fy * ty * rz * rz)

    @wp.func
    def rotmat_to_quat_vjp(q: vec4, g: mat33) -> vec4:
        # d/dq of <g, R(q)> for q = (w, x, y, z)
        w = q[0]
        x = q[1]
        y = q[2]
        z = q[3]
        two = scalar(2.0)
        four = scalar(4.0)
        gw = two * (-z * g[0, 1] + y * g[0, 2] + z * g[1, 0] - x * g[1, 2] - y * g[2, 0] + x * g[2, 1])
        gx = two * (y * g[0, 1] + z * g[0, 2] + y * g[1, 0] - w * g[1, 2] + z * g[2, 0] + w * g[2, 1])
        gx = gx - four * x * (g[1, 1] + g[2, 2])
        gy = two * (x * g[0, 1] + w * g[0, 2] + x * g[1, 0] + z * g[1, 2] - w * g[2, 0] + z * g[2, 1])
        gy = gy - four * y * (g[0, 0] + g[2, 2])
        gz = two * (-w * g[0, 1] + x * g[0, 2] + w * g[1, 0] + y * g[1, 2] + x * g[2, 0] + y * g[2, 1])
        gz = gz - four * z * (g[0, 0] + g[1, 1])
        return vec4(gw, gx, gy, gz)

    @wp.func
    def quat_normalize_vjp(qraw: vec4, q: vec4, g: vec4) -> vec4:
        return (g - q * wp.dot(q, g)) / wp.length(qraw)

    @wp.kernel
    def raster_project_fwd(
        means: wp.array(dtype=vec3),
        quats: wp.array(dtype=vec4),
        scales: wp.array(dtype=vec3),
        opacities: wp.array(dtype=scalar),
        viewmats: wp.array(dtype=mat44),
        Ks: wp.array(dtype=mat33),
        n_gaussians: int,
        width: int,
        height: int,
        near: scalar,
        far: scalar,
        eps2d: scalar,
        # outputs
        means2d: wp.array(dtype=vec2),
        conics: wp.array(dtype=vec3),
        depths: wp.array(dtype=scalar),
        extents: wp.array(dtype=vec2),
    ):
        pair = wp.tid()
        v = pair // n_gaussians
        n = pair - v * n_gaussians
        vm = viewmats[v]
        W = view_rotation(vm)
        p = W * means[n] + vec3(vm[0, 3], vm[1, 3], vm[2, 3])
        depths[pair] = p[2]
        o = opacities[n]
        # NaN fails every comparison, so "not (o >= min)" also culls a NaN opacity
        if not (p[2] >= near and p[2] <= far and o >= scalar(ALPHA_MIN)) or not wp.isfinite(p):
            return
        qraw = quats[n]
        s3 = scales[n]
        K = Ks[v]
        # undefined inputs are culled, not rendered: zero / non-finite quaternion, negative or non-finite
        # scale, fx or fy <= 0, a singular view rotation (the validating path rejects them instead)
        if not (wp.dot(qraw, qraw) > scalar(0.0)) or not wp.isfinite(qraw) or not wp.isfinite(s3):
            return
        if not (s3[0] >= scalar(0.0) and s3[1] >= scalar(0.0) and s3[2] >= scalar(0.0)):
            return
        if not (K[0, 0] > scalar(0.0) and K[1, 1] > scalar(0.0)) or not wp.isfinite(K):
            return
        if not (wp.abs(wp.determinant(W)) > scalar(1.0e-6)):
            return
        q = wp.normalize(qraw)
        M = quat_to_rotmat(q) * wp.diag(s3)
        cov_c = W * (M * wp.transpose(M)) * wp.transpose(W)
        J = jacobian(K, p, clip_limits(K, width, height))
        cov = J * cov_c * wp.transpose(J) + mat22(eps2d, scalar(0.0), scalar(0.0), eps2d)
        det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
        if not (det > scalar(0.0)):
            return
        rz = scalar(1.0) / p[2]
        m2 = vec2(K[0, 0] * p[0] * rz + K[0, 2], K[1, 1] * p[1] * rz + K[1, 2])
        k = wp.sqrt(scalar(2.0) * wp.log(scalar(255.0) * o))
        e2 = vec2(k * wp.sqrt(cov[0, 0]), k * wp.sqrt(cov[1, 1]))
        if not (wp.isfinite(m2) and wp.isfinite(e2)):
            return
        means2d[pair] = m2
        conics[pair] = vec3(cov[1, 1] / det, -cov[0, 1] / det, cov[0, 0] / det)
        extents[pair] = e2

    @wp.kernel
    def raster_project_bwd(
        means: wp.array(dtype=vec3),
        quats: wp.array(dtype=vec4),
        scales: wp.array(dtype=vec3),
        viewmats: wp.array(dtype=mat44),
        Ks: wp.array(dtype=mat33),
        extents: wp.array(dtype=vec2),
        adj_means2d: wp.array(dtype=vec2),
        adj_conics: wp.array(dtype=vec3),
        adj_depths: wp.array(dtype=scalar),
        n_gaussians: int,
        width: int,
        height: int,
        eps2d: scalar,
        # outputs
        adj_means: wp.array(dtype=vec3),
        adj_quats: wp.array(dtype=vec4),
        adj_scales: wp.array(dtype=vec3),
    ):
        pair = wp.tid()
        v = pair // n_gaussians
        n = pair - v * n_gaussians
        vm = viewmats[v]
        W = view_rotation(vm)
        p = W * means[n] + vec3(vm[0, 3], vm[1, 3], vm[2, 3])
        # depth is an output for every pair (culled ones included)
        adj_p = vec3(scalar(0.0), scalar(0.0), adj_depths[pair])
        if extents[pair][0] > scalar(0.0):
            K = Ks[v]
            fx = K[0, 0]
            fy = K[1, 1]
            lim = clip_limits(K, width, height)
            qraw = quats[n]
            q = wp.normalize(qraw)
            R = quat_to_rotmat(q)
            s = scales[n]
            M = R * wp.diag(s)
            cov_c = W * (M * wp.transpose(M)) * wp.transpose(W)
            J = jacobian(K, p, lim)
            cov = J * cov_c * wp.transpose(J) + mat22(eps2d, scalar(0.0), scalar(0.0), eps2d)
            det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
            conic = mat22(cov[1, 1] / det, -cov[0, 1] / det, -cov[1, 0] / det, cov[0, 0] / det)
            g = adj_conics[pair]
            half = scalar(0.5)
            adj_conic = mat22(g[0], half * g[1], half * g[1], g[2])
            adj_cov = -(conic * adj_conic * conic)
            # mean2d = (fx x / z + cx, fy y / z + cy)
            rz = scalar(1.0) / p[2]
            rz2 = rz * rz
            rz3 = rz2 * rz
            gm = adj_means2d[pair]
            adj_p = adj_p + vec3(fx * rz * gm[0], fy * rz * gm[1], -(fx * p[0] * gm[0] + fy * p[1] * gm[1]) * rz2)
            # cov = J cov_c J^T
            adj_J = adj_cov * J * wp.transpose(cov_c) + wp.transpose(adj_cov) * J * cov_c
            adj_cov_c = wp.transpose(J) * adj_cov * J
            tx = p[2] * wp.min(lim[0], wp.max(-lim[1], p[0] * rz))
            ty = p[2] * wp.min(lim[2], wp.max(-lim[3], p[1] * rz))
            ax = scalar(0.0)
            ay = scalar(0.0)
            az = -fx * rz2 * adj_J[0, 0] - fy * rz2 * adj_J[1, 1]
            az = az + scalar(2.0) * fx * tx * rz3 * adj_J[0, 2] + scalar(2.0) * fy * ty * rz3 * adj_J[1, 2]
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
            adj_p = adj_p + vec3(ax, ay, az)
            # cov_c = W Sigma W^T, Sigma = M M^T, M = R S
            adj_sigma = wp.transpose(W) * adj_cov_c * W
            adj_M = (adj_sigma + wp.transpose(adj_sigma)) * M
            adj_R = adj_M * wp.diag(s)
            RtM = wp.transpose(R) * adj_M
            wp.atomic_add(adj_scales, n, vec3(RtM[0, 0], RtM[1, 1], RtM[2, 2]))
            wp.atomic_add(adj_quats, n, quat_normalize_vjp(qraw, q, rotmat_to_quat_vjp(q, adj_R)))
        wp.atomic_add(adj_means, n, wp.transpose(W) * adj_p)

    return SimpleNamespace(fwd=raster_project_fwd, bwd=raster_project_bwd, vec2=vec2, vec3=vec3, vec4=vec4,
                           mat33=mat33, mat44=mat44)

KERNELS = {wp.float32: _build(wp.float32), wp.float64: _build(wp.float64)}

def raster_project(means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d,
                   means2d, conics, depths, extents, *, device):
    """Launch the projection for every (view, Gaussian) pair; outputs must be zero-initialised."""
    n = means.shape[0]
    v = viewmats.shape[0]
    k = KERNELS[means.dtype._wp_scalar_type_]
    wp.launch(k.fwd, dim=v * n, device=device,
              inputs=[means, quats, scales, opacities, viewmats, Ks, n, width, height, near, far, eps2d],
              outputs=[means2d, conics, depths, extents])

def raster_project_backward(means, quats, scales, viewmats, Ks, extents, adj_means2d, adj_conics, adj_depths,
                            width, height, eps2d, adj_means, adj_quats, adj_scales, *, device):
    """Accumulate the projection's vector-Jacobian product into zero-initialised adjoint arrays."""
    n = means.shape[0]
    v = viewmats.shape[0]
    k = KERNELS[means.dtype._wp_scalar_type_]
    wp.launch(k.bwd, dim=v * n, device=device,
              inputs=[means, quats, scales, viewmats, Ks, extents, adj_means2d, adj_conics, adj_depths,
                      n, width, height, eps2d],
              outputs=[adj_means, adj_quats, adj_scales])
