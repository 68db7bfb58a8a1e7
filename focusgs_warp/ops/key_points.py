"""Fused key points + projection: :func:`project_key_points_warp`, the Warp twin of the deformable attention's
``gaussian_key_points`` followed by ``project_to_unit`` (``focusgs_warp.model.deformable_attention``).

For query q (a Gaussian) and key point p, with local offset ``l_p`` (the 7 fixed ones of ``fixed_offsets``, then
the learned ones) in units of the query's scales:

    x_qp = mean_q + R(quat_q / max(|quat_q|, 1e-12)) (l_p * scale_q),   uvn[v, q, p] = project_v(x_qp) / (W, H)

with ``geometry.project_points``' projection (z <= eps: divided by eps, masked) and ``mask = z > eps and
0 < uvn < 1`` (strict). Values, mask and gradients are the twin's; the twin is ~80 torch operators forward per
call, this op one Warp launch forward and one backward (kernel maths and thread layout in
``focusgs_warp.kernels.key_points``). It never waits on the device.

Gradients: of ``uvn`` with respect to ``means``, ``scales``, ``quats_wxyz`` (through the normalisation) and the
learned offsets; the mask has none. ``Ks`` and ``viewmats`` get none: the model's cameras are data, never
parameters, so a camera tensor that requires grad (with grad mode on) is rejected with a ValueError rather than
silently given a zero gradient (the torch twin ``project_to_unit`` differentiates them, if that is ever needed).

dtypes: the kernels run in the means' dtype (float32 or float64); the other inputs are cast to it (bf16 learned
offsets under autocast are read as float32, as the twin's ``torch.cat`` with the float32 fixed offsets promotes
them). ``uvn`` is in the means' dtype, each gradient in its input's dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from focusgs_warp.checks import check_same_device, check_tensor
from focusgs_warp.runtime import init, stream_scope, wp_float, wp_view

_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


@dataclass(frozen=True)
class KeyPointProjection:
    """Result of :func:`project_key_points_warp` (the layout of ``project_to_unit``; unpacks as ``uvn, mask``).

    Attributes:
        uvn: [V, Q, P, 2] pixel coordinates divided by (W, H), so (0, 1) spans the image; differentiable.
        mask: [V, Q, P] bool, camera z > eps and 0 < u < 1 and 0 < v < 1 (strict).
    """

    uvn: torch.Tensor
    mask: torch.Tensor

    def __iter__(self):
        return iter((self.uvn, self.mask))


def _dense(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``t`` detached, contiguous, in ``dtype`` (saved for backward, whose gradients are ``empty_like`` these)."""
    return t.detach().to(dtype).contiguous()


def _views(dtype: torch.dtype, means, scales, quats, learned, Ks, viewmats) -> list:
    """Warp views of the kernels' inputs (vec3 / vec4 / mat33 / mat44 of ``dtype``'s float type)."""
    from focusgs_warp.kernels.generic import mat, vec

    s = wp_float(dtype)
    return [wp_view(means, vec(3, s)), wp_view(scales, vec(3, s)), wp_view(quats, vec(4, s)),
            wp_view(learned, vec(3, s)), wp_view(Ks, mat(3, 3, s)), wp_view(viewmats, mat(4, 4, s))]


class _KeyPoints(torch.autograd.Function):
    """(means, scales, quats_wxyz, learned | None, Ks, viewmats) -> (uvn, mask); hand-written Warp backward."""

    @staticmethod
    def forward(ctx, means, scales, quats_wxyz, learned, Ks, viewmats, fix_scale, image_size, eps):
        from focusgs_warp.kernels import key_points as kk

        dtype = means.dtype
        Q, V = means.shape[0], Ks.shape[0]
        n_learned = 0 if learned is None else learned.shape[1]
        ins = [_dense(t, dtype) for t in (means, scales, quats_wxyz)]
        ins.append(means.new_empty(Q, 0, 3) if learned is None else _dense(learned, dtype))
        ins += [_dense(t, dtype) for t in (Ks, viewmats)]
        options = kk.key_point_options(fix_scale=fix_scale, eps=eps, image_size=image_size, scalar=wp_float(dtype))
        P = kk.NUM_FIXED + n_learned
        uvn = means.new_empty(V, Q, P, 2)
        mask = torch.empty(V, Q, P, dtype=torch.bool, device=means.device)
        with stream_scope(means.device):
            kk.key_points_fwd_launch(*_views(dtype, *ins), options, wp_view(uvn, _vec(2, dtype)), wp_view(mask))
        ctx.save_for_backward(*ins)
        ctx.options = options
        ctx.dtypes = (scales.dtype, quats_wxyz.dtype, None if learned is None else learned.dtype)
        ctx.mark_non_differentiable(mask)
        return uvn, mask

    @staticmethod
    def backward(ctx, adj_uvn, _adj_mask):
        from focusgs_warp.kernels import key_points as kk

        ins = ctx.saved_tensors
        means = ins[0]
        dtype = means.dtype
        adj = [torch.empty_like(t) for t in ins[:4]]  # written in full by the kernel
        with stream_scope(means.device):
            kk.key_points_bwd_launch(*_views(dtype, *ins), ctx.options,
                                     wp_view(_dense(adj_uvn, dtype), _vec(2, dtype)),
                                     wp_view(adj[0], _vec(3, dtype)), wp_view(adj[1], _vec(3, dtype)),
                                     wp_view(adj[2], _vec(4, dtype)), wp_view(adj[3], _vec(3, dtype)))
        scales_dtype, quats_dtype, learned_dtype = ctx.dtypes
        out = [adj[0], adj[1].to(scales_dtype), adj[2].to(quats_dtype),
               None if learned_dtype is None else adj[3].to(learned_dtype)]
        out = [g if need else None for g, need in zip(out, ctx.needs_input_grad[:4])]
        return *out, None, None, None, None, None


def _vec(length: int, dtype: torch.dtype):
    from focusgs_warp.kernels.generic import vec

    return vec(length, wp_float(dtype))


def _check_inputs(means, scales, quats_wxyz, learned_offsets, Ks, viewmats, fix_scale, image_size, eps) -> None:
    """Shapes, dtypes, devices and options of :func:`project_key_points_warp` (no device values are read)."""
    dims: dict[str, int] = {}
    check_tensor("means", means, ("Q", 3), dims=dims, dtype=(torch.float32, torch.float64))
    check_tensor("scales", scales, ("Q", 3), dims=dims, dtype=_FLOATS)
    check_tensor("quats_wxyz", quats_wxyz, ("Q", 4), dims=dims, dtype=_FLOATS)
    if learned_offsets is not None:
        check_tensor("learned_offsets", learned_offsets, ("Q", "P_l", 3), dims=dims, dtype=_FLOATS)
    check_tensor("Ks", Ks, ("V", 3, 3), dims=dims, dtype=_FLOATS)
    check_tensor("viewmats", viewmats, ("V", 4, 4), dims=dims, dtype=_FLOATS)
    check_same_device(means=means, scales=scales, quats_wxyz=quats_wxyz, learned_offsets=learned_offsets, Ks=Ks,
                      viewmats=viewmats)
    if torch.is_grad_enabled():
        for name, cam in (("Ks", Ks), ("viewmats", viewmats)):
            if cam.requires_grad:
                raise ValueError(f"{name}: requires grad, but project_key_points_warp gives the cameras no "
                                 "gradient (detach them, or use the torch path project_to_unit)")
    for name, value in (("fix_scale", fix_scale), ("eps", eps)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite float, got {value!r}")
    if eps <= 0:
        raise ValueError(f"eps: expected a depth > 0 [m], got {eps!r}")
    if (not isinstance(image_size, (tuple, list)) or len(image_size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in image_size)):
        raise ValueError(f"image_size: expected (H, W) positive ints in pixels, got {image_size!r}")


def project_key_points_warp(means: torch.Tensor, scales: torch.Tensor, quats_wxyz: torch.Tensor,
                            learned_offsets: torch.Tensor | None, Ks: torch.Tensor, viewmats: torch.Tensor, *,
                            fix_scale: float, image_size: tuple[int, int], eps: float) -> KeyPointProjection:
    """Key points of every query (7 fixed + learned) projected into every view, in fused Warp kernels.

    Args:
        means: [Q, 3] world metres, float32 / float64 (the dtype everything is computed in).
        scales: [Q, 3] linear per-axis scales, metres.
        quats_wxyz: [Q, 4] (w, x, y, z), normalised here (``F.normalize``).
        learned_offsets: [Q, P_l, 3] activated learned local offsets in units of ``scales``, or None (P_l = 0).
        Ks: [V, 3, 3] pixels (fx, fy, cx, cy are read); viewmats: [V, 4, 4] world -> camera (OpenCV). No gradient.
        fix_scale: the fixed key points sit at +- fix_scale * scale along each local axis.
        image_size: (H, W) pixels of the image ``Ks`` refer to.
        eps: camera z <= eps [m] is behind the camera (masked).

    Returns: :class:`KeyPointProjection` ``(uvn [V, Q, P, 2], mask [V, Q, P])`` with P = 7 + P_l, as
    ``project_to_unit(gaussian_key_points(...))``; ``uvn`` differentiable in means, scales, quats_wxyz and
    learned_offsets.

    Raises:
        TypeError / ValueError: a non-tensor, wrong dtype, shape or device, bad option, or cameras that require
        grad, naming the argument.
    """
    _check_inputs(means, scales, quats_wxyz, learned_offsets, Ks, viewmats, fix_scale, image_size, eps)
    init()
    uvn, mask = _KeyPoints.apply(means, scales, quats_wxyz, learned_offsets, Ks, viewmats, float(fix_scale),
                                 (int(image_size[0]), int(image_size[1])), float(eps))
    return KeyPointProjection(uvn, mask)
