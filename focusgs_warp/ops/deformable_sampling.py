"""Fused multi-view deformable sampling: :func:`sample_multiview_warp`, the Warp twin of ``sample_multiview``.

``sample_multiview_warp(feature_maps, uvn, weights)`` has the signature, shapes, values, gradients and return
dtype of :func:`focusgs_warp.model.deformable_attention.sample_multiview` (the torch twin):

    out[q, c] = sum_v sum_l sum_p weights[q, v, l, p, g(c)] * grid_sample(feature_maps[l][v], 2 uvn[v, q, p] - 1)[c]

with ``g(c) = c // (C // G)``, bilinear, zero padding, align_corners=False (kernel maths and thread layouts, per
(query, channel) on CUDA and per query on the CPU, in ``focusgs_warp.kernels.deformable_sampling``). It is one
forward launch and two backward launches for all views, levels and points, instead of the twin's loop over levels
and views, and it never waits on the device: the twin groups the (query, view) pairs with non-zero weight on the
host (two syncs), this op skips zero weights inside the kernel.

Gradients: as the twin's for the feature maps and ``uvn`` (grid_sample's, through the clamp of the grid to
[-2, 2]); for ``weights`` the dot of the sampled group channels with the output gradient, and exactly 0 for a
weight that is exactly 0 (it is not read). The twin reads whole (query, view) pairs, so it forms that gradient for
a zero weight whose pair has another non-zero weight and leaves it 0 otherwise; through the masked softmax that
produces the weights neither reaches the logits (``w (g - sum w g)`` is 0 at w = 0). A NaN coordinate reads
nothing here (value and gradients 0) where grid_sample returns NaN; the model masks such points (weight 0) anyway.

dtypes: the kernels run in float64 when any of the inputs is float64, else in float32 (bf16 / fp16 feature maps
under autocast are read as float32, as grid_sample runs under autocast). The output is in
``torch.result_type(feature_maps[0], weights)``; each gradient in its input's dtype. The channels-last float copy
of the feature maps the kernels read ([V, sum H_l W_l, C]) is kept for the backward.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from focusgs_warp.checks import check_same_device, check_tensor
from focusgs_warp.runtime import init, stream_scope, wp_float, wp_view

_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _vec2(dtype: torch.dtype):
    from focusgs_warp.kernels.generic import vec

    return vec(2, wp_float(dtype))


def _channels_last(feature_maps: Sequence[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
    """The maps [V, C, H_l, W_l] as one contiguous ``[V, sum_l H_l W_l, C]`` buffer in ``dtype``: one copy (cast and
    transpose together) per level, none for a single map that is already channels-last in ``dtype``."""
    V, C = feature_maps[0].shape[:2]
    first = feature_maps[0].detach().permute(0, 2, 3, 1)
    if len(feature_maps) == 1:  # (a same-dtype .to() returns the permuted view itself: .contiguous() copies it)
        cast = first if first.dtype == dtype else first.to(dtype, memory_format=torch.contiguous_format)
        return cast.contiguous().reshape(V, -1, C)
    total = sum(f.shape[2] * f.shape[3] for f in feature_maps)
    buf = torch.empty(V, total, C, dtype=dtype, device=first.device)
    start = 0
    for fmap in feature_maps:
        h, w = fmap.shape[2:]
        buf[:, start:start + h * w].view(V, h, w, C).copy_(fmap.detach().permute(0, 2, 3, 1))
        start += h * w
    return buf


class _SampleMultiview(torch.autograd.Function):
    """(uvn [V, Q, P, 2], weights [Q, V, L, P, G], *feature_maps) -> [Q, C]; hand-written Warp backward."""

    @staticmethod
    def forward(ctx, uvn, weights, *feature_maps):
        from focusgs_warp.kernels import deformable_sampling as kd

        Q, V, L, P, G = weights.shape
        C = feature_maps[0].shape[1]
        f64 = any(t.dtype == torch.float64 for t in (uvn, weights, *feature_maps))
        dtype = torch.float64 if f64 else torch.float32
        feats = _channels_last(feature_maps, dtype)
        uvn_k = uvn.detach().to(dtype).contiguous()
        weights_k = weights.detach().to(dtype).contiguous()
        levels = kd.deformable_levels([f.shape[2:] for f in feature_maps])
        out = feats.new_empty(Q, C)
        fwd = kd.deformable_sample_fwd_rows_launch if out.device.type == "cpu" else kd.deformable_sample_fwd_launch
        with stream_scope(out.device):
            fwd(wp_view(feats), wp_view(uvn_k, _vec2(dtype)), wp_view(weights_k.view(Q, V, L * P, G)), levels,
                wp_view(out))
        ctx.save_for_backward(feats, uvn_k, weights_k)
        ctx.levels = levels
        ctx.map_shapes = [tuple(f.shape[2:]) for f in feature_maps]
        ctx.dtypes = (uvn.dtype, weights.dtype, [f.dtype for f in feature_maps])
        return out.to(torch.result_type(feature_maps[0], weights))

    @staticmethod
    def backward(ctx, adj_out):
        from focusgs_warp.kernels import deformable_sampling as kd

        feats, uvn_k, weights_k = ctx.saved_tensors
        uvn_dtype, weights_dtype, map_dtypes = ctx.dtypes
        Q, V, L, P, G = weights_k.shape
        C = feats.shape[2]
        adj_out = adj_out.to(feats.dtype).contiguous()
        vec2 = _vec2(feats.dtype)
        w4 = wp_view(weights_k.view(Q, V, L * P, G))
        adj_uvn = adj_weights = None
        adj_maps = [None] * len(ctx.map_shapes)
        with stream_scope(feats.device):
            if any(ctx.needs_input_grad[2:]):
                adj_feats = torch.zeros(feats.shape, dtype=feats.dtype, device=feats.device)  # contiguous: written
                bwd = (kd.deformable_sample_bwd_features_rows_launch if feats.device.type == "cpu"
                       else kd.deformable_sample_bwd_features_launch)
                bwd(wp_view(uvn_k, vec2), w4, ctx.levels, wp_view(adj_out), wp_view(adj_feats))
                start = 0
                for i, (h, w) in enumerate(ctx.map_shapes):
                    if ctx.needs_input_grad[2 + i]:  # a channels-last view: no copy unless the dtype changes
                        adj = adj_feats[:, start:start + h * w].view(V, h, w, C).permute(0, 3, 1, 2)
                        adj_maps[i] = adj.to(map_dtypes[i])
                    start += h * w
            if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
                adj_w = torch.empty_like(weights_k)
                adj_u = torch.empty_like(uvn_k)
                kd.deformable_sample_bwd_points_launch(wp_view(feats), wp_view(uvn_k, vec2), w4, ctx.levels,
                                                       wp_view(adj_out), wp_view(adj_w.view(Q, V, L * P, G)),
                                                       wp_view(adj_u, vec2))
                if ctx.needs_input_grad[0]:
                    adj_uvn = adj_u.to(uvn_dtype)
                if ctx.needs_input_grad[1]:
                    adj_weights = adj_w.to(weights_dtype)
        return adj_uvn, adj_weights, *adj_maps


def _check_inputs(feature_maps, uvn, weights) -> None:
    """Shapes, dtypes and devices of :func:`sample_multiview_warp`'s arguments (no device values are read)."""
    if not isinstance(feature_maps, (list, tuple)) or len(feature_maps) == 0:
        got = f"{len(feature_maps)} tensors" if isinstance(feature_maps, (list, tuple)) else type(feature_maps).__name__
        raise ValueError(f"feature_maps: expected a non-empty list of [V, C, H_l, W_l] tensors, got {got}")
    from focusgs_warp.kernels.deformable_sampling import MAX_LEVELS

    if len(feature_maps) > MAX_LEVELS:
        raise ValueError(f"feature_maps: at most {MAX_LEVELS} levels, got {len(feature_maps)}")
    dims: dict[str, int] = {}
    for i, fmap in enumerate(feature_maps):
        check_tensor(f"feature_maps[{i}]", fmap, ("V", "C", f"H{i}", f"W{i}"), dims=dims, dtype=_FLOATS)
    check_tensor("uvn", uvn, ("V", "Q", "P", 2), dims=dims, dtype=_FLOATS)
    check_tensor("weights", weights, ("Q", "V", len(feature_maps), "P", "G"), dims=dims, dtype=_FLOATS)
    if dims["G"] == 0 or dims["C"] % dims["G"]:
        raise ValueError(f"weights: the group axis G={dims['G']} must divide the feature channels C={dims['C']}")
    check_same_device(**{f"feature_maps[{i}]": f for i, f in enumerate(feature_maps)}, uvn=uvn, weights=weights)


def sample_multiview_warp(feature_maps, uvn: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear read of every view and level, summed over V, L, P, in fused Warp kernels.

    Args:
        feature_maps: L tensors [V, C, H_l, W_l] (L <= 8), float16 / bfloat16 / float32 / float64.
        uvn: [V, Q, P, 2] unit image coordinates (pixel / (W, H); see ``project_to_unit``).
        weights: [Q, V, L, P, G]; channel c belongs to group c // (C // G). Exactly-zero weights are not read.

    Returns: [Q, C] in ``torch.result_type(feature_maps[0], weights)``; differentiable in all three inputs
    (module docstring for the gradient of a zero weight).

    Raises:
        TypeError / ValueError: a non-tensor, non-float dtype, wrong shape, level count or device, naming the argument.
    """
    _check_inputs(feature_maps, uvn, weights)
    init()
    return _SampleMultiview.apply(uvn, weights, *feature_maps)
