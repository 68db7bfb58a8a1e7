"""Camera geometry in torch (docs/conventions.md): pixel rays, Plücker coordinates, projection.

All functions are differentiable and batched over views; ``viewmats`` are world-to-camera (OpenCV),
``Ks`` in pixels, pixel centres at +0.5, depth = camera z.

They run with autocast off, in the promoted dtype of their float tensor arguments (float32 for bfloat16
points and float32 cameras): under bf16 autocast the einsums below would otherwise run as bf16 matmuls, which
rounds camera coordinates at street depths by decimetres and moved projections by a median 0.16 px, at most
1.8 px, at 400x224 (precision.py: camera geometry stays in full precision).
"""

from __future__ import annotations

import functools

import torch


def full_precision(fn):
    """``fn`` with autocast off and its float tensor arguments promoted to one dtype (at least their widest)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        tensors = [a for a in args if isinstance(a, torch.Tensor)]
        floats = [a.dtype for a in tensors if a.is_floating_point()]
        dtype = functools.reduce(torch.promote_types, floats) if floats else None
        args = tuple(a.to(dtype) if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args)
        with torch.autocast(device_type=tensors[0].device.type, enabled=False):
            return fn(*args, **kwargs)

    return wrapped


@full_precision
def camera_centers(viewmats: torch.Tensor) -> torch.Tensor:
    """Camera centres in world, [V, 3], from world-to-camera ``viewmats`` [V, 4, 4]."""
    R = viewmats[..., :3, :3]
    t = viewmats[..., :3, 3:]
    return -(R.transpose(-1, -2) @ t)[..., 0]


@full_precision
def pixel_rays(Ks: torch.Tensor, viewmats: torch.Tensor, height: int, width: int):
    """Ray origins and directions for every pixel centre.

    Returns:
        origins [V, H, W, 3] (camera centres, world) and dirs [V, H, W, 3]: world directions with unit
        camera-z component (not unit length), so ``origins + d * dirs`` is the point at camera-z depth d.
    """
    device, dtype = Ks.device, Ks.dtype
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    fx, fy = Ks[:, 0, 0, None, None], Ks[:, 1, 1, None, None]
    cx, cy = Ks[:, 0, 2, None, None], Ks[:, 1, 2, None, None]
    x = (u[None] - cx) / fx
    y = (v[None] - cy) / fy
    cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # [V, H, W, 3]
    R = viewmats[:, :3, :3]
    dirs = torch.einsum("vji,vhwj->vhwi", R, cam)  # R^T @ cam
    origins = camera_centers(viewmats)[:, None, None, :].expand_as(dirs)
    return origins, dirs


def plucker_rays(origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Plücker embedding (o x d_hat, d_hat) with unit direction d_hat, [..., 6]."""
    d = torch.nn.functional.normalize(dirs, dim=-1)
    return torch.cat([torch.cross(origins, d, dim=-1), d], dim=-1)


@full_precision
def project_points(points: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor, *, eps: float = 1e-5):
    """Project world points into every view.

    Args:
        points: [..., P, 3] world points.
        Ks, viewmats: [V, 3, 3], [V, 4, 4].

    Returns:
        uv [V, ..., P, 2] pixel coordinates (continuous, pixel centres at +0.5), depth [V, ..., P]
        (camera z), valid [V, ..., P] (depth > eps). uv of invalid points is finite but meaningless.
    """
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3)
    cam = torch.einsum("vij,pj->vpi", R, flat) + t[:, None, :]
    z = cam[..., 2]
    zs = torch.where(z > eps, z, torch.full_like(z, eps))
    u = Ks[:, None, 0, 0] * cam[..., 0] / zs + Ks[:, None, 0, 2]
    v = Ks[:, None, 1, 1] * cam[..., 1] / zs + Ks[:, None, 1, 2]
    V = viewmats.shape[0]
    uv = torch.stack([u, v], dim=-1).reshape(V, *shape, 2)
    return uv, z.reshape(V, *shape), (z > eps).reshape(V, *shape)


def look_at_viewmat(eye, target, up=(0.0, 0.0, 1.0), *, dtype=torch.float32) -> torch.Tensor:
    """World-to-camera (OpenCV) matrix of a camera at ``eye`` looking at ``target``, [4, 4]."""
    eye = torch.as_tensor(eye, dtype=dtype)
    target = torch.as_tensor(target, dtype=dtype)
    up = torch.as_tensor(up, dtype=dtype)
    z = torch.nn.functional.normalize(target - eye, dim=0)
    x = torch.nn.functional.normalize(torch.cross(z, up, dim=0), dim=0)
    y = torch.cross(z, x, dim=0)
    R = torch.stack([x, y, z], dim=0)
    m = torch.eye(4, dtype=dtype)
    m[:3, :3] = R
    m[:3, 3] = -R @ eye
    return m
