"""Brute-force pure-torch twin of :func:`focusgs_warp.ops.rasterize` (tests and debugging only).

Every Gaussian is evaluated at every pixel centre of every view, Gaussians are depth-sorted per view
and composited front to back with the same cut-offs (alpha >= 1/255, alpha <= 0.99, stop before
T <= 1e-4). No tiles, no binning, no Warp: gradients come from torch autograd. Memory is
O(V * H * W * N): keep scenes tiny.
"""

from __future__ import annotations

import math

import torch

# gsplat's constants, restated on purpose: the twin imports nothing from kernels/ (STYLE.md layers)
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [N, 3, 3] from quaternions (w, x, y, z) [N, 4] (normalised here)."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(-1, 3, 3)


def project(means, quats, scales, viewmats, Ks, width, height, *, near_plane=0.01, far_plane=1e10, eps2d=0.3):
    """EWA projection of every (view, Gaussian) pair.

    Returns means2d [V, N, 2], conics [V, N, 3] (a, b, c of the inverse 2D covariance), depths [V, N]
    and a validity mask [V, N] (inside [near, far] and positive-definite covariance).
    """
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    p = torch.einsum("vij,nj->vni", R, means) + t[:, None]
    x, y, z = p.unbind(-1)
    M = quat_to_rotmat(quats) * scales[:, None, :]
    cov = M @ M.transpose(-1, -2)
    cov_c = R[:, None] @ cov[None] @ R[:, None].transpose(-1, -2)
    fx, fy, cx, cy = (Ks[:, 0, 0, None], Ks[:, 1, 1, None], Ks[:, 0, 2, None], Ks[:, 1, 2, None])
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    zs = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    tx = zs * torch.minimum(torch.maximum(x / zs, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
    ty = zs * torch.minimum(torch.maximum(y / zs, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / zs, zero, -fx * tx / zs**2, zero, fy / zs, -fy * ty / zs**2], -1).reshape(*z.shape, 2, 3)
    cov2d = J @ cov_c @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype, device=means.device)
    a, b, c = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det = a * c - b * b
    valid = (z >= near_plane) & (z <= far_plane) & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)
    return means2d, conics, z, valid


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height, *, background=None,
              near_plane=0.01, far_plane=1e10, eps2d=0.3):
    """Reference render: rgb [V, H, W, 3], depth [V, H, W] (sum w_i z_i), alpha [V, H, W]."""
    V = viewmats.shape[0]
    means2d, conics, depths, valid = project(means, quats, scales, viewmats, Ks, width, height,
                                             near_plane=near_plane, far_plane=far_plane, eps2d=eps2d)
    valid = valid & (opacities[None] >= ALPHA_MIN)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=means.dtype, device=means.device) + 0.5,
                            torch.arange(width, dtype=means.dtype, device=means.device) + 0.5, indexing="ij")
    pix = torch.stack([xs, ys], -1).reshape(-1, 2)  # [P, 2]
    if background is None:
        background = torch.zeros(3, dtype=means.dtype, device=means.device)
    bg = background.expand(V, 3) if background.dim() == 1 else background
    rgbs, ds, alphas = [], [], []
    for v in range(V):
        order = torch.argsort(depths[v], stable=True)
        m, cn, z = means2d[v, order], conics[v, order], depths[v, order]
        d = m[None] - pix[:, None]  # [P, N, 2]
        sigma = 0.5 * (cn[None, :, 0] * d[..., 0] ** 2 + cn[None, :, 2] * d[..., 1] ** 2) \
            + cn[None, :, 1] * d[..., 0] * d[..., 1]
        alpha = torch.clamp(opacities[order][None] * torch.exp(-sigma), max=ALPHA_MAX)
        keep = valid[v, order][None] & (sigma >= 0) & (alpha >= ALPHA_MIN)
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
        t_after = torch.cumprod(1.0 - alpha, dim=1)
        included = t_after > T_MIN
        alpha = torch.where(included, alpha, torch.zeros_like(alpha))
        t_after = torch.cumprod(1.0 - alpha, dim=1)
        t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
        w = alpha * t_before
        t_final = t_after[:, -1] if t_after.shape[1] else torch.ones(pix.shape[0], dtype=means.dtype)
        rgbs.append((w @ colors[order] + t_final[:, None] * bg[v]).reshape(height, width, 3))
        ds.append((w @ z).reshape(height, width))
        alphas.append((1.0 - t_final).reshape(height, width))
    return torch.stack(rgbs), torch.stack(ds), torch.stack(alphas)


def gaussian_extent_sigmas(opacity: float) -> float:
    """Standard deviations at which ``opacity * exp(-k^2 / 2)`` falls to 1/255."""
    return math.sqrt(2.0 * math.log(255.0 * opacity))
