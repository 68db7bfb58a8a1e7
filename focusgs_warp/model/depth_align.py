"""Per-view scale alignment of a monocular pseudo depth across the overlapping surround views.

A monocular metric depth network gets each image's scale a few percent wrong, independently per image
(``data/pseudo_depth.py`` draws ``exp(N(0, 0.08))`` per view). Placed at such depths (depth init, rows (b)
and (d)), each view's Gaussians of one surface sit at a different depth, and novel views between the cameras
see the copies apart. ``scripts/depth_scale.py`` measured that the GPU-trained demo model passes 94 % of each
view's scale error through its bounded depth residual.

:func:`align_depth_scales` removes the views' scale disagreement from the depths alone, before the model sees
them. Every pixel of view a with a depth in ``depth_range`` is lifted to its world point, projected into every
other view b, and compared with b's depth at the pixel it lands in (nearest pixel): ``r = log z_b(X) - log
d_b``. For far points (depth >> the rig's baseline) scaling view a by ``exp(t_a)`` and b by ``exp(t_b)``
shifts ``r`` by ``t_a - t_b``, so the median ``m_ab`` of the pair's residuals (a robust one: occluded points
and edges give outliers; only ``|r| < max_log_error`` count) measures the pair's disagreement. The log scales
solve ``t_a - t_b = -m_ab`` over all pairs with at least ``min_pixels`` matches in least squares, with the mean
of the views' ``t`` fixed at 0: one common scale of the rig cannot be seen from the images and stays as it
was. Because the shift is only approximately ``t_a - t_b`` (the cameras are not at one point), the solve is
repeated ``iterations`` times on the corrected depths. Views without any overlap keep ``t = 0``.

Not part of the paper's protocol (Omni-Scene feeds Metric3D's depth as it is): ``PixelBranchConfig.depth_align``,
off by default.
"""

from __future__ import annotations

import torch

from focusgs_warp.checks import check_tensor
from focusgs_warp.geometry import pixel_rays, project_points


@torch.no_grad()
def pair_log_offsets(depth: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor, *,
                     depth_range: tuple[float, float], stride: int, max_log_error: float
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(median [V, V], count [V, V])``: for every ordered pair (a, b), a != b, the median of
    ``log z_b(X_a) - log d_b`` over view a's pixels (every ``stride``-th row and column) whose world point X_a
    lands inside view b on a pixel with a depth in ``depth_range`` and whose ``|log ratio| < max_log_error``;
    ``count`` of such pixels (the median is 0 where the count is 0). All views and pairs in one batch, no host
    read (the unmatched entries are NaN for ``nanmedian``)."""
    v, h, w = depth.shape
    near, far = depth_range
    origins, dirs = pixel_rays(Ks, viewmats, h, w)
    sub = (slice(None), slice(stride // 2, None, stride), slice(stride // 2, None, stride))
    d_sub = depth[sub].reshape(v, -1)  # [Va, P]
    points = (origins[sub] + depth[sub][..., None] * dirs[sub]).reshape(v, -1, 3)  # [Va, P, 3]
    uv, z, front = project_points(points, Ks, viewmats)  # [Vb, Va, P, 2], [Vb, Va, P]
    col, row = torch.floor(uv[..., 0]).long(), torch.floor(uv[..., 1]).long()
    inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    views = torch.arange(v, device=depth.device)[:, None, None]
    d_b = depth[views, row.clamp(0, h - 1), col.clamp(0, w - 1)]  # [Vb, Va, P]: b's depth where X_a lands
    in_range = lambda d: (d > near) & (d < far)  # noqa: E731
    ok = inside & in_range(d_b) & in_range(d_sub)[None] & (z > near)
    ok &= views != torch.arange(v, device=depth.device)[None, :, None]  # no view against itself
    r = torch.log(torch.where(ok, z, 1.0).double()) - torch.log(torch.where(ok, d_b, 1.0).double())
    ok &= r.abs() < max_log_error
    count = ok.sum(-1)  # [Vb, Va]
    median = torch.nan_to_num(torch.where(ok, r, float("nan")).nanmedian(-1).values)
    return median.T.contiguous(), count.T.contiguous()  # indexed [a, b]


@torch.no_grad()
def solve_log_scales(median: torch.Tensor, count: torch.Tensor, *, min_pixels: int) -> torch.Tensor:
    """Log scales ``t`` [V] (float64) with ``t_a - t_b = -median[a, b]`` in least squares over the pairs with at
    least ``min_pixels`` matches, each weighted by the square root of its count; mean 0 over the views in some
    such pair, 0 for the others.

    Solved on the tensors' device without a host read: the normal equations of the weighted pairs are a graph
    Laplacian ``L t = -(rowsum(W m) - colsum(W m))`` (``W`` the pair weights squared, i.e. the counts), to which
    the gauge adds ``g l l^T`` (``l`` the linked views) and every unlinked view a 1 on its diagonal. The pair
    residuals do not change when a constant is added to the linked views, so the gauge holds exactly at the
    optimum whatever ``g``; a ridge of 1e-12 of the largest diagonal entry keeps a rig split into separate groups
    solvable (each group's offset then the smallest that keeps the sum 0)."""
    v = median.shape[0]
    off_diagonal = ~torch.eye(v, dtype=torch.bool, device=median.device)
    weight = torch.where((count >= min_pixels) & off_diagonal, count.double(), 0.0)  # [a, b]
    wm = weight * median.double()
    linked = ((weight > 0).any(0) | (weight > 0).any(1)).double()
    laplacian = torch.diag(weight.sum(0) + weight.sum(1)) - weight - weight.T
    gauge = weight.amax().clamp(min=1.0)
    system = laplacian + gauge * linked[:, None] * linked[None, :] + torch.diag(1.0 - linked)
    system = system + 1e-12 * system.diagonal().amax() * torch.eye(v, dtype=system.dtype, device=system.device)
    rhs = -(wm.sum(1) - wm.sum(0))
    t, _ = torch.linalg.solve_ex(system, rhs)  # SPD, no error check: no host read
    return t * linked


@torch.no_grad()
def align_depth_scales(depth: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor, *,
                       depth_range: tuple[float, float] = (0.5, 100.0), stride: int = 2, min_pixels: int = 100,
                       max_log_error: float = 0.5, iterations: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """``(depth * exp(t)[:, None, None], t)``: the depths [V, H, W] (m, 0 = none; any value outside
    ``depth_range`` is scaled too but never matched) with each view's scale corrected so the views agree where
    they overlap (module docstring); ``t`` [V] the log scales applied, mean 0 over the overlapping views."""
    check_tensor("depth", depth, ("V", "H", "W"))
    v = depth.shape[0]
    check_tensor("Ks", Ks, (v, 3, 3))
    check_tensor("viewmats", viewmats, (v, 4, 4))
    near, far = depth_range
    if not 0 < near < far:
        raise ValueError(f"depth_range: expected 0 < near < far, got {depth_range}")
    for name, value in (("stride", stride), ("min_pixels", min_pixels), ("iterations", iterations)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: expected a positive int, got {value!r}")
    if not max_log_error > 0:
        raise ValueError(f"max_log_error: expected > 0, got {max_log_error}")
    Ks64, viewmats64 = Ks.double(), viewmats.double()
    t = torch.zeros(v, dtype=torch.float64, device=depth.device)
    with torch.autocast(device_type=depth.device.type, enabled=False):  # float64 geometry under bf16 autocast too
        for _ in range(iterations):
            current = depth.double() * torch.exp(t)[:, None, None]
            median, count = pair_log_offsets(current, Ks64, viewmats64, depth_range=depth_range, stride=stride,
                                             max_log_error=max_log_error)
            t = t + solve_log_scales(median, count, min_pixels=min_pixels)
    return (depth * torch.exp(t).to(depth.dtype)[:, None, None]), t
