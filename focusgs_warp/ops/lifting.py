"""3D uncertainty subspace lifting (paper "3D Uncertainty Subspace Lifting").

Every lifted pixel ``(x, y)`` of view ``v`` gets its ray and segment (``docs/conventions.md``):

- ``o = c2w translation`` (camera centre, world), ``r = R_c2w K^-1 [x + 0.5, y + 0.5, 1]^T`` (un-normalised,
  unit camera-z component), so ``o + d r`` is the point at camera-z depth ``d``, as for the pixel-aligned
  Gaussians ``mu = o + d r + delta``;
- ``Delta = kappa_rel * d + kappa_abs``; ``p1 = o + (d + Delta) r``;
- ``p0 = o + max(d - Delta, near_min) r``: the near end is moved up to the plane ``z_cam = near_min`` when the
  paper's ``d - Delta`` would be closer (or behind the camera). This is the only deviation from the paper's
  equation and is reported per segment through ``t_near``.

A pixel is lifted iff ``mask`` is set and ``depth > near_min`` (so depth 0, "no measurement", and negative
depth are skipped). Non-finite depth is an error, not skipped. The union of the segments is O_3d.

Defaults (the paper gives none): ``kappa_rel = 0.1``, ``kappa_abs = 0.5`` m, ``near_min = 0.1`` m: at 20 m the
segment spans 17.5-22.5 m; at 2 m it spans 1.3-2.7 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from focusgs_warp.checks import check_device_values, check_finite_float, check_same_device, check_tensor, finite_check
from focusgs_warp.runtime import init, stream_scope, wp_view


@dataclass(frozen=True)
class RaySegments:
    """Lifted ray segments, one row per lifted pixel, in (view, row, column) order.

    Attributes:
        p0, p1: ``[S, 3]`` float32 near / far endpoints, world metres.
        origins: ``[S, 3]`` float32 camera centres, world metres.
        dirs: ``[S, 3]`` float32 ray directions with unit camera-z component (not unit length).
        depth: ``[S]`` float32 pixel depth d (camera z, metres), the segment's nominal midpoint.
        t_near, t_far: ``[S]`` float32 camera-z depths of p0 and p1 (``p = o + t r``).
        view_index: ``[S]`` int64 view of each segment.
        pixel_index: ``[S]`` int64 flat pixel index ``y * W + x``.
        image_size: ``(H, W)`` of the depth maps, to decode ``pixel_index``.
    """

    p0: torch.Tensor
    p1: torch.Tensor
    origins: torch.Tensor
    dirs: torch.Tensor
    depth: torch.Tensor
    t_near: torch.Tensor
    t_far: torch.Tensor
    view_index: torch.Tensor
    pixel_index: torch.Tensor
    image_size: tuple[int, int]

    @property
    def count(self) -> int:
        """Number of segments S."""
        return int(self.p0.shape[0])

    def lengths(self) -> torch.Tensor:
        """``[S]`` float64 world length of each segment, metres."""
        return torch.linalg.vector_norm((self.p1 - self.p0).double(), dim=-1)


def _inverse_3x3(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(m^-1, det m)`` of a ``[..., 3, 3]`` batch by the adjugate (rows' cross products), elementwise.

    A dozen elementwise operators instead of ``torch.linalg``: no LU factorisation, no library call, no error
    check that syncs on CUDA (``linalg.inv`` reads its info back). Singular rows give inf / NaN; the caller checks
    ``det`` first.
    """
    r0, r1, r2 = m.unbind(-2)
    c0, c1, c2 = torch.linalg.cross(r1, r2), torch.linalg.cross(r2, r0), torch.linalg.cross(r0, r1)
    det = (r0 * c0).sum(-1)
    return torch.stack((c0, c1, c2), dim=-1) / det[..., None, None], det


def camera_frames(Ks: torch.Tensor, viewmats: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``K^-1 [V,3,3]``, ``R_c2w [V,3,3]``, ``t_c2w [V,3]`` in float32, inverted in float64.

    ``viewmats`` are read as affine world-to-camera transforms ``[A | t]`` (their bottom row is ignored, as the
    rasterizer and gsplat ignore it): ``R_c2w = A^-1``, ``t_c2w = -A^-1 t``.
    Raises ValueError naming the argument when a matrix is not finite or singular (one host sync on CUDA).
    """
    frames, checks = _camera_frames(Ks, viewmats)
    check_device_values(checks)
    return frames


def _camera_frames(Ks, viewmats):
    """:func:`camera_frames` unchecked: ``((k_inv, rot, trans), checks)``, the ``check_device_values`` pairs that
    must hold before the frames are used, so a caller can read them with its own host values."""
    k64, w64 = Ks.double(), viewmats.double()
    k_inv, k_det = _inverse_3x3(k64)
    rot, w_det = _inverse_3x3(w64[:, :3, :3])
    checks = [
        finite_check("Ks", Ks),
        finite_check("viewmats", viewmats),
        ((k_det.abs() >= 1e-12).all(), lambda: f"Ks: expected invertible intrinsics, got determinant(s) {k_det.tolist()}"),
        ((w_det.abs() >= 1e-12).all(), lambda: "viewmats: expected invertible world-to-camera matrices, got "
                                               f"determinant(s) of the rotation block {w_det.tolist()}"),
    ]
    trans = -(rot @ w64[:, :3, 3:]).squeeze(-1)
    return (k_inv.float().contiguous(), rot.float().contiguous(), trans.float().contiguous()), checks


def _check_inputs(depth, mask, Ks, viewmats, kappa_rel, kappa_abs, near_min):
    """Shapes, dtypes, devices and the scalars (host only); the values are checked on the device after."""
    dims: dict[str, int] = {}
    check_tensor("depth", depth, ("V", "H", "W"), dims=dims, dtype=torch.float32)
    check_tensor("mask", mask, ("V", "H", "W"), dims=dims, dtype=torch.bool)
    check_tensor("Ks", Ks, ("V", 3, 3), dims=dims, dtype=(torch.float32, torch.float64))
    check_tensor("viewmats", viewmats, ("V", 4, 4), dims=dims, dtype=(torch.float32, torch.float64))
    check_same_device(depth=depth, mask=mask, Ks=Ks, viewmats=viewmats)
    kappa_rel = check_finite_float("kappa_rel", kappa_rel, minimum=0.0)
    kappa_abs = check_finite_float("kappa_abs", kappa_abs, minimum=0.0)
    if kappa_rel == 0.0 and kappa_abs == 0.0:
        raise ValueError("kappa_rel, kappa_abs: at least one must be > 0 (segments would have zero length)")
    near_min = check_finite_float("near_min", near_min, minimum=0.0, strict=True)
    return kappa_rel, kappa_abs, near_min


def lift_segments(
    depth: torch.Tensor,
    mask: torch.Tensor,
    Ks: torch.Tensor,
    viewmats: torch.Tensor,
    *,
    kappa_rel: float = 0.1,
    kappa_abs: float = 0.5,
    near_min: float = 0.1,
) -> RaySegments:
    """Lift the masked pixels of every view to world ray segments (module docstring has the rule).

    Args:
        depth: ``[V, H, W]`` float32 camera-z depth, metres, finite.
        mask: ``[V, H, W]`` bool, pixels to lift (e.g. ``ambiguity_mask(depth).mask``).
        Ks: ``[V, 3, 3]`` pinhole intrinsics in pixels.
        viewmats: ``[V, 4, 4]`` world-to-camera matrices.
        kappa_rel: relative half-thickness (unitless), >= 0.
        kappa_abs: absolute half-thickness, metres, >= 0 (not both zero).
        near_min: closest camera-z depth of a segment end, metres, > 0.

    Returns:
        :class:`RaySegments` on ``depth``'s device (S = number of lifted pixels, possibly 0).
    """
    kappa_rel, kappa_abs, near_min = _check_inputs(depth, mask, Ks, viewmats, kappa_rel, kappa_abs, near_min)
    init()
    import warp as wp

    from focusgs_warp.kernels import lifting as k

    device = depth.device
    depth, mask = depth.contiguous(), mask.contiguous()
    n = depth.numel()
    flags = torch.zeros(max(n, 1), dtype=torch.int32, device=device)
    slots = torch.zeros_like(flags)
    with stream_scope(device):  # flags only read depth and mask (a NaN depth flags nothing), so they may go first
        k.lift_flag_launch(wp_view(depth), wp_view(mask), near_min, wp_view(flags))
        k.lift_scan(wp_view(flags), wp_view(slots))
    (k_inv, rot, trans), checks = _camera_frames(Ks, viewmats)
    # The value checks and the count (exclusive scan + last flag) in one host read.
    count = check_device_values([finite_check("depth", depth), *checks], read=slots[-1] + flags[-1])
    out = _empty_outputs(count, device)
    if count:
        with stream_scope(device):
            cams = k.lift_cameras(wp_view(k_inv, wp.mat33), wp_view(rot, wp.mat33), wp_view(trans, wp.vec3))
            views = {name: wp_view(t, wp.vec3 if t.dim() == 2 else None) for name, t in out.items()}
            k.lift_segments_launch(wp_view(depth), wp_view(flags), wp_view(slots), cams, kappa_rel, kappa_abs,
                                   near_min, k.lift_segments_out(**views))
    return RaySegments(
        p0=out["p0"], p1=out["p1"], origins=out["origins"], dirs=out["dirs"], depth=out["depth"],
        t_near=out["t_near"], t_far=out["t_far"], view_index=out["view_index"].long(),
        pixel_index=out["pixel_index"].long(), image_size=(int(depth.shape[1]), int(depth.shape[2])))


def _empty_outputs(count: int, device) -> dict[str, torch.Tensor]:
    vec = {name: torch.empty(count, 3, dtype=torch.float32, device=device) for name in ("p0", "p1", "origins", "dirs")}
    flt = {name: torch.empty(count, dtype=torch.float32, device=device) for name in ("depth", "t_near", "t_far")}
    idx = {name: torch.empty(count, dtype=torch.int32, device=device) for name in ("view_index", "pixel_index")}
    return {**vec, **flt, **idx}
