"""Multi-view deformable attention for 3D queries (GaussianFormer ``DeformableFeatureAggregation`` style).

Each query (a Gaussian: mean, scale, rotation, feature) owns a set of 3D key points: 7 fixed ones (its
centre and +-``fix_scale`` times its scale along each local axis) plus ``num_learnable`` offsets
predicted from its feature. Every key point is projected into all V cameras
(:func:`focusgs_warp.geometry.project_points`, docs/conventions.md: OpenCV cameras, ``Ks`` in pixels,
pixel centres at +0.5); points behind a camera or outside its image are masked. Attention logits
``[Q, V, L, P, G]`` (views, feature levels, key points, channel groups) come from
``Linear(feature + positional embedding [+ camera embedding])``; masked logits are -inf and the softmax
runs jointly over V x L x P per group; queries whose points all miss get weight 0 (no NaN, forward or
backward). Features are read with ``F.grid_sample(bilinear, zeros, align_corners=False)`` at
``2 uv / (W, H) - 1``: with pixel centres at +0.5 this maps image pixel centres exactly onto feature
map cell centres at any stride. The weighted sum over V, L, P goes through an output Linear and a
residual ("add") or a concatenation ("cat"). ``sampler`` picks how that sum is read: :func:`sample_multiview`
(torch, per-view ``grid_sample``) or :func:`focusgs_warp.ops.deformable_sampling.sample_multiview_warp` (fused
Warp kernels, no host sync); both give the same values and gradients upstream of the softmax. ``key_points`` picks
how the key points are built and projected: :func:`gaussian_key_points` + :func:`project_to_unit` (torch, ~80
operators forward) or :func:`focusgs_warp.ops.key_points.project_key_points_warp` (one fused Warp launch forward,
one backward); same values, mask and gradients.

:class:`MultiViewAggregation` is the part after the key points (projection, weights, sampling, output
projection); the volume branch reuses it with pillar key points, and the attention passes it their projection
instead. Shapes: ``Q`` queries, ``V`` views, ``L`` levels, ``P`` key points per query, ``G`` groups, ``C``
channels. One scene per call (no batch).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import torch
import torch.nn.functional as F
from torch import nn

from focusgs_warp import paper
from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.config import check_fields
from focusgs_warp.geometry import full_precision, project_points
from focusgs_warp.ops.deformable_sampling import sample_multiview_warp
from focusgs_warp.ops.key_points import project_key_points_warp

CAMERA_DESCRIPTOR_DIMS = 16  # [R | t] rows (12) + fx/W, fy/H, cx/W, cy/H (4)


class ResidualMode(str, Enum):
    """How the attention output joins the input feature."""

    ADD = "add"  # output = proj(aggregated) + feature, [Q, C]
    CAT = "cat"  # output = cat(proj(aggregated), feature), [Q, 2C] (GaussianFormer default)


class Sampler(str, Enum):
    """Who reads the weighted bilinear samples (same values, and the same gradients upstream of the softmax)."""

    TORCH = "torch"  # sample_multiview: grid_sample + index_add per level and view, 2 host syncs per call
    WARP = "warp"  # sample_multiview_warp: one fused Warp launch forward, two backward, no host sync


class KeyPointBackend(str, Enum):
    """Who builds and projects the key points of the Gaussian queries (same uvn, mask and gradients)."""

    TORCH = "torch"  # gaussian_key_points + project_to_unit: ~80 small torch operators forward per block
    WARP = "warp"  # project_key_points_warp: one fused Warp launch forward, one backward


@dataclass(frozen=True)
class MultiViewDeformableAttentionConfig:
    """Options of :class:`MultiViewDeformableAttention` (defaults: GaussianFormer base config)."""

    embed_dims: int = 128
    """C: query feature and image feature channels (after ``value_channels`` projection)."""
    num_groups: int = 4
    """G: channel groups with their own attention weights; must divide ``embed_dims``."""
    num_levels: int = 1
    """L: number of feature-map levels passed to forward (1 = the stride-4 map, like Omni-Scene)."""
    num_learnable: int = 6
    """Learned key points per query, on top of the 7 fixed ones (0 = fixed only)."""
    fix_scale: float = 0.45
    """Fixed key points sit at +-fix_scale * scale along each local axis (plus the centre)."""
    learnable_scale: float = 6.0
    """Learned offset = (sigmoid(Linear(feature)) - 0.5) * learnable_scale * scale, per local axis."""
    use_camera_embed: bool = True
    """Condition the weights on a per-camera embedding of (R, t, normalised intrinsics)."""
    num_cams: int = paper.NUM_VIEWS
    """V expected by forward; only used (and checked) when ``use_camera_embed`` is False."""
    residual: ResidualMode = ResidualMode.ADD
    """"add" (output [Q, C]) or "cat" (output [Q, 2C])."""
    attn_drop: float = 0.0
    """Training only: probability of dropping a (view, level, point, group) entry before the softmax."""
    proj_drop: float = 0.0
    """Dropout after the output projection."""
    value_channels: int | None = None
    """Channels of the given feature maps when they differ from ``embed_dims`` (adds a 1x1 projection)."""
    depth_eps: float = 1e-5
    """Key points with camera z <= depth_eps [m] are behind the camera and masked."""
    sampler: Sampler = Sampler.TORCH
    """"torch" (:func:`sample_multiview`) or "warp" (fused kernels, :func:`sample_multiview_warp`)."""
    key_points: KeyPointBackend = KeyPointBackend.TORCH
    """"torch" (:func:`gaussian_key_points` + :func:`project_to_unit`) or "warp" (one fused kernel forward, one
    backward: :func:`focusgs_warp.ops.key_points.project_key_points_warp`); same uvn, mask and gradients. "warp"
    computes in the means' dtype, as the torch path does (autocast off in its geometry, also under bf16 autocast);
    it gives the cameras no gradient (they are data, never parameters)."""

    def __post_init__(self) -> None:
        check_fields(self)
        check_positive_int("embed_dims", self.embed_dims)
        check_positive_int("num_groups", self.num_groups)
        if self.embed_dims % self.num_groups:
            raise ValueError(f"num_groups: must divide embed_dims={self.embed_dims}, got {self.num_groups}")
        check_positive_int("num_levels", self.num_levels)
        check_positive_int("num_learnable", self.num_learnable, minimum=0)
        check_finite_float("fix_scale", self.fix_scale, minimum=0.0)
        check_finite_float("learnable_scale", self.learnable_scale, minimum=0.0)
        check_positive_int("num_cams", self.num_cams)
        for name in ("attn_drop", "proj_drop"):
            p = check_finite_float(name, getattr(self, name), minimum=0.0)
            if p >= 1.0:
                raise ValueError(f"{name}: expected a probability in [0, 1), got {p}")
        if self.value_channels is not None:
            check_positive_int("value_channels", self.value_channels)
        check_finite_float("depth_eps", self.depth_eps, minimum=0.0, strict=True)

    @property
    def num_points(self) -> int:
        """P: key points per query (7 fixed + learned)."""
        return 7 + self.num_learnable

    @property
    def out_dims(self) -> int:
        """Channels of the module output: C for "add", 2C for "cat"."""
        return self.embed_dims * (2 if self.residual is ResidualMode.CAT else 1)


def quat_to_rotmat(quats_wxyz: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] from quaternions (w, x, y, z) [..., 4] (normalised here)."""
    w, x, y, z = F.normalize(quats_wxyz, dim=-1).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quats_wxyz.shape[:-1], 3, 3)


def fixed_offsets(fix_scale: float, *, dtype=None, device=None) -> torch.Tensor:
    """The 7 fixed local offsets [7, 3] (centre, then +-fix_scale along x, y, z), in units of scale."""
    eye = torch.eye(3, dtype=dtype, device=device) * fix_scale
    return torch.cat([torch.zeros(1, 3, dtype=dtype, device=device), torch.stack([eye, -eye], 1).reshape(6, 3)])


@full_precision
def gaussian_key_points(means, scales, quats_wxyz, local_offsets) -> torch.Tensor:
    """World key points [Q, P, 3] = mean + R(quat) (local_offsets * scale).

    ``local_offsets`` [Q, P, 3] or [P, 3] are in units of the per-axis scales [Q, 3] (metres). Autocast off, in
    the inputs' promoted dtype (:func:`focusgs_warp.geometry.full_precision`): bf16 learned offsets and float32
    Gaussians give float32 points, as the fused ``key_points: warp`` path computes them.
    """
    local = local_offsets * scales[:, None, :]
    return means[:, None, :] + torch.einsum("qij,qpj->qpi", quat_to_rotmat(quats_wxyz), local)


def camera_descriptor(Ks: torch.Tensor, viewmats: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Per-camera conditioning vector [V, 16]: rows of [R | t] (metres) and fx/W, fy/H, cx/W, cy/H."""
    H, W = image_size
    intr = torch.stack([Ks[:, 0, 0] / W, Ks[:, 1, 1] / H, Ks[:, 0, 2] / W, Ks[:, 1, 2] / H], dim=-1)
    return torch.cat([viewmats[:, :3, :4].reshape(-1, 12), intr], dim=-1)


def project_to_unit(points, Ks, viewmats, *, image_size: tuple[int, int], eps: float):
    """Project world points [Q, P, 3] into every view.

    Returns:
        uvn [V, Q, P, 2]: pixel coordinates divided by (W, H), so (0, 1) spans the image;
        mask [V, Q, P]: camera z > eps and 0 < u/W < 1 and 0 < v/H < 1 (strict, as BEVFormer).
    """
    H, W = image_size
    uv, _, front = project_points(points, Ks, viewmats, eps=eps)
    uvn = uv / uv.new_tensor([W, H])
    inside = (uvn > 0).all(-1) & (uvn < 1).all(-1)
    return uvn, front & inside


def masked_joint_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax of ``logits`` [Q, V, L, P, G] over (V, L, P) per (Q, G), masked entries weight 0.

    Rows with no valid entry give all-zero weights; forward and backward stay finite.
    """
    Q, V, L, P, G = logits.shape
    mask = mask.expand_as(logits)
    x = logits.masked_fill(~mask, float("-inf")).permute(0, 4, 1, 2, 3).reshape(Q, G, V * L * P)
    valid = mask.permute(0, 4, 1, 2, 3).reshape(Q, G, V * L * P).any(-1, keepdim=True)
    # All-missed rows would be softmax(-inf...) = NaN: give them finite logits, then zero them.
    x = x.masked_fill(~valid, 0.0)
    w = torch.softmax(x, dim=-1) * valid
    return w.reshape(Q, G, V, L, P).permute(0, 2, 3, 4, 1)


def sample_multiview(feature_maps, uvn: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear read of every view and level, summed over V, L, P.

    Args:
        feature_maps: L tensors [V, C, H_l, W_l].
        uvn: [V, Q, P, 2] unit image coordinates (see :func:`project_to_unit`).
        weights: [Q, V, L, P, G]; channel c belongs to group c // (C // G).

    Returns: [Q, C].

    Only the (query, view) pairs with a non-zero weight are read: a query near an occlusion boundary sees
    1-2 of the 6 surround views, so reading every view (and permuting a [V, C, Q, P] tensor for one
    einsum, as an earlier version did) did ~3x the work and memory. Skipping exactly-zero weights changes
    no value; the gradient with respect to a zero weight is left 0 when its whole (query, view) pair is 0
    (it is not read; a zero weight in a pair with a non-zero one is read and gets its gradient), which changes
    nothing upstream of :func:`masked_joint_softmax`, whose gradient at a zero weight is w (g - sum w g) = 0.
    Costs two host syncs. The fused twin is
    :func:`focusgs_warp.ops.deformable_sampling.sample_multiview_warp` (config ``sampler: warp``).
    """
    Q, V, L, P, G = weights.shape
    C = feature_maps[0].shape[1]
    # Points far outside carry zero weight; bounding the grid keeps grid_sample's index maths finite
    # (|grid| >= 2 reads only zero padding, so bounding it changes no value or gradient).
    grid = (2.0 * uvn - 1.0).clamp(-2.0, 2.0)
    active = (weights.detach() != 0).flatten(2).any(-1)  # [Q, V]
    view_of_pair, query_of_pair = active.T.nonzero(as_tuple=True)  # view-major
    per_view = query_of_pair.split(torch.bincount(view_of_pair, minlength=V).tolist())
    out = None  # accumulated in the sampled values' dtype (float32 under autocast, where grid_sample runs in it)
    for level, fmap in enumerate(feature_maps):
        for v, queries in enumerate(per_view):
            n = queries.numel()
            if n == 0:
                continue
            sampled = F.grid_sample(fmap[v:v + 1], grid[v, queries][None], mode="bilinear", padding_mode="zeros",
                                    align_corners=False)[0].reshape(G, C // G, n, P)
            w = weights[queries, v, level].permute(2, 0, 1)[:, None]  # [G, 1, n, P]
            part = (sampled * w).sum(-1).permute(2, 0, 1)
            out = (part.new_zeros(Q, G, C // G) if out is None else out).index_add(0, queries, part)
    if out is None:  # nothing seen: zeros that keep the inputs in the graph (zero gradients, not None)
        out = weights.new_zeros(Q, G, C // G) + 0.0 * (grid.sum() + weights.sum() + sum(f.sum() for f in feature_maps))
    return out.to(torch.result_type(feature_maps[0], weights)).reshape(Q, C)


def _linear_relu_ln(in_dims: int, dims: int, loops: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(loops):
        layers += [nn.Linear(in_dims, dims), nn.ReLU(inplace=True), nn.LayerNorm(dims)]
        in_dims = dims
    return nn.Sequential(*layers)


class MultiViewAggregation(nn.Module):
    """Projection, masked joint softmax weights, sampling and output projection for given key points.

    ``num_points`` P is the number of key points per query the caller passes; ``config.num_learnable``
    and ``fix_scale`` are not used here.
    """

    def __init__(self, config: MultiViewDeformableAttentionConfig, *, num_points: int) -> None:
        super().__init__()
        self.config = config
        self.num_points = check_positive_int("num_points", num_points)
        C, G, L = config.embed_dims, config.num_groups, config.num_levels
        per_cam = G * L * num_points
        if config.use_camera_embed:
            self.camera_encoder = _linear_relu_ln(CAMERA_DESCRIPTOR_DIMS, C, 2)
            self.weights_fc = nn.Linear(C, per_cam)
        else:
            self.camera_encoder = None
            self.weights_fc = nn.Linear(C, config.num_cams * per_cam)
        self.value_proj = None
        if config.value_channels is not None and config.value_channels != C:
            self.value_proj = nn.Conv2d(config.value_channels, C, kernel_size=1)
        self.output_proj = nn.Linear(C, C)
        self.proj_drop = nn.Dropout(config.proj_drop)
        # Zero weights: the initial distribution is uniform over the valid entries (mmcv, GaussianFormer).
        nn.init.zeros_(self.weights_fc.weight)
        nn.init.zeros_(self.weights_fc.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def logits(self, features, Ks, viewmats, *, image_size, pos_embed=None) -> torch.Tensor:
        """Attention logits [Q, V, L, P, G] from features [Q, C] (+ pos_embed [Q, C])."""
        cfg = self.config
        Q, V = features.shape[0], Ks.shape[0]
        x = features if pos_embed is None else features + pos_embed
        if self.camera_encoder is not None:
            cam = self.camera_encoder(camera_descriptor(Ks, viewmats, image_size).to(x.dtype))  # [V, C]
            raw = self.weights_fc(x[:, None, :] + cam[None])  # [Q, V, L*P*G]
        else:
            if V != cfg.num_cams:
                raise ValueError(f"Ks: expected num_cams={cfg.num_cams} views (use_camera_embed=False), got {V}")
            raw = self.weights_fc(x)
        return raw.reshape(Q, V, cfg.num_levels, self.num_points, cfg.num_groups)

    def forward(self, features, key_points, feature_maps, Ks, viewmats, *, image_size, pos_embed=None,
                projection=None):
        """Aggregate image features at ``key_points`` [Q, P, 3] (world, m) for queries ``features`` [Q, C].

        ``projection``: the key points' ``(uvn [V, Q, P, 2], mask [V, Q, P])`` as :func:`project_to_unit` returns
        them, already computed (then ``key_points`` is None); by default :func:`project_to_unit` of ``key_points``.

        Returns: [Q, C], after the output projection and dropout (no residual).
        """
        cfg = self.config
        if (key_points is None) == (projection is None):
            raise ValueError("key_points: give either key_points [Q, P, 3] or projection=(uvn, mask), not both")
        if projection is None:
            uvn, mask = project_to_unit(key_points, Ks, viewmats, image_size=image_size, eps=cfg.depth_eps)
        else:
            uvn, mask = projection
        logits = self.logits(features, Ks, viewmats, image_size=image_size, pos_embed=pos_embed)
        full = mask.permute(1, 0, 2)[:, :, None, :, None].expand_as(logits)
        if self.training and cfg.attn_drop > 0:
            full = full & (torch.rand_like(logits) >= cfg.attn_drop)
        weights = masked_joint_softmax(logits, full)
        maps = feature_maps if self.value_proj is None else [self.value_proj(m) for m in feature_maps]
        sample = sample_multiview_warp if cfg.sampler is Sampler.WARP else sample_multiview
        return self.proj_drop(self.output_proj(sample(maps, uvn, weights.to(maps[0].dtype))))


def check_cameras(feature_maps, Ks, viewmats, image_size, *, num_levels: int, channels: int, dims: dict):
    """Validate the camera/feature arguments shared by the attention modules (errors name them)."""
    check_tensor("Ks", Ks, ("V", 3, 3), dims=dims)
    check_tensor("viewmats", viewmats, ("V", 4, 4), dims=dims)
    if not isinstance(feature_maps, (list, tuple)) or len(feature_maps) != num_levels:
        got = len(feature_maps) if isinstance(feature_maps, (list, tuple)) else type(feature_maps).__name__
        raise ValueError(f"feature_maps: expected a list of num_levels={num_levels} tensors, got {got}")
    for i, fmap in enumerate(feature_maps):
        check_tensor(f"feature_maps[{i}]", fmap, ("V", channels, f"H{i}", f"W{i}"), dims=dims)
    if (
        not isinstance(image_size, (tuple, list))
        or len(image_size) != 2
        or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in image_size)
    ):
        raise ValueError(f"image_size: expected (H, W) positive ints in pixels, got {image_size!r}")


class MultiViewDeformableAttention(nn.Module):
    """GaussianFormer-style deformable feature aggregation of Gaussian queries from V views.

    forward(features [Q, C], means [Q, 3], scales [Q, 3], quats_wxyz [Q, 4], feature_maps (L x
    [V, C_v, H_l, W_l]), Ks [V, 3, 3], viewmats [V, 4, 4], image_size=(H, W), pos_embed [Q, C] | None)
    -> [Q, C] ("add") or [Q, 2C] ("cat"). ``image_size`` is the image ``Ks`` refer to, in pixels.
    """

    def __init__(self, config: MultiViewDeformableAttentionConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or MultiViewDeformableAttentionConfig()
        if not isinstance(config, MultiViewDeformableAttentionConfig):
            raise TypeError(f"config: expected MultiViewDeformableAttentionConfig, got {type(config).__name__}")
        self.learnable_fc = None
        if config.num_learnable > 0:
            self.learnable_fc = nn.Linear(config.embed_dims, config.num_learnable * 3)
            nn.init.xavier_uniform_(self.learnable_fc.weight)
            nn.init.zeros_(self.learnable_fc.bias)
        self.aggregation = MultiViewAggregation(config, num_points=config.num_points)

    def learned_offsets(self, features) -> torch.Tensor | None:
        """Learned local offsets [Q, num_learnable, 3] in units of scale, (sigmoid(fc(x)) - 0.5) * learnable_scale;
        None when num_learnable = 0."""
        if self.learnable_fc is None:
            return None
        learned = torch.sigmoid(self.learnable_fc(features)).reshape(features.shape[0], self.config.num_learnable, 3)
        return (learned - 0.5) * self.config.learnable_scale

    def key_points(self, features, means, scales, quats_wxyz) -> torch.Tensor:
        """World key points [Q, P, 3]: 7 fixed, then the learned ones."""
        Q = features.shape[0]
        # Built per call in the query dtype (a float32 buffer cast to float64 would round fix_scale).
        local = fixed_offsets(self.config.fix_scale, dtype=means.dtype, device=means.device)[None].expand(Q, 7, 3)
        learned = self.learned_offsets(features)
        if learned is not None:
            local = torch.cat([local, learned], dim=1)
        return gaussian_key_points(means, scales, quats_wxyz, local)

    def project(self, features, means, scales, quats_wxyz, Ks, viewmats, *, image_size):
        """The key points' ``(uvn [V, Q, P, 2], mask [V, Q, P])`` (:func:`project_to_unit`'s), by ``key_points``."""
        cfg = self.config
        if cfg.key_points is KeyPointBackend.WARP:
            return tuple(project_key_points_warp(means, scales, quats_wxyz, self.learned_offsets(features), Ks,
                                                 viewmats, fix_scale=cfg.fix_scale, image_size=image_size,
                                                 eps=cfg.depth_eps))
        points = self.key_points(features, means, scales, quats_wxyz)
        return project_to_unit(points, Ks, viewmats, image_size=image_size, eps=cfg.depth_eps)

    def forward(self, features, means, scales, quats_wxyz, feature_maps, Ks, viewmats, *, image_size, pos_embed=None):
        cfg = self.config
        dims: dict[str, int] = {}
        check_tensor("features", features, ("Q", cfg.embed_dims), dims=dims)
        check_tensor("means", means, ("Q", 3), dims=dims)
        check_tensor("scales", scales, ("Q", 3), dims=dims)
        check_tensor("quats_wxyz", quats_wxyz, ("Q", 4), dims=dims)
        if pos_embed is not None:
            check_tensor("pos_embed", pos_embed, ("Q", cfg.embed_dims), dims=dims)
        channels = cfg.embed_dims if cfg.value_channels is None else cfg.value_channels
        check_cameras(feature_maps, Ks, viewmats, image_size, num_levels=cfg.num_levels, channels=channels, dims=dims)
        image_size = tuple(image_size)
        projection = self.project(features, means, scales, quats_wxyz, Ks, viewmats, image_size=image_size)
        out = self.aggregation(features, None, feature_maps, Ks, viewmats, image_size=image_size,
                               pos_embed=pos_embed, projection=projection)
        if cfg.residual is ResidualMode.ADD:
            return out + features
        return torch.cat([out, features], dim=-1)
