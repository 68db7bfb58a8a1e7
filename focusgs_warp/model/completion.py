"""Targeted structure completion (paper Sec. "Targeted Structure Completion"; GaussianFormer-style blocks).

Queries: ``Q`` anchors [Q, 3] (world, m; e.g. points sampled on the lifted ambiguity segments, or uniformly in
the volume for the "random S.C." row) + a learnable feature embedding + an anchor embedding (MLP of Fourier
features of xyz, log-scale and rotation, recomputed after every block as in GaussianFormer). ``n_blocks``
blocks of::

    self-context (submanifold sparse conv on the queries' voxels, residual) -> LayerNorm
    -> multi-view deformable attention (key points around each query, all V cameras, masked joint softmax)
    -> FFN (asymmetric when the attention concatenates) -> LayerNorm
    -> structural compensation MLP: mean = anchor + tanh(.) * unit_xyz (residual, bounded);
       scale, rotation, opacity, colour regressed directly.

``use_self_context`` / ``use_cross_view`` remove the first / second stage (ablation rows "w/o S.A." and
"w/o C.A."). The module sees only anchors, image features and cameras, so it can sit on any base model
(the paper's "MVSplat + FocusGS"); pass ``base`` to also get the union G_base U G_comp. One scene per call.
Conventions: docs/conventions.md (quaternions wxyz, linear scales, post-activation opacity and colour).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import torch
from torch import nn

from focusgs_warp import paper
from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.config import check_fields
from focusgs_warp.model.deformable_attention import (MultiViewDeformableAttention, MultiViewDeformableAttentionConfig,
                                                     ResidualMode)
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.ops.sparse_conv import SparseConv3d, build_voxel_geometry


class MeanUpdate(str, Enum):
    """Where each block's bounded mean residual is applied."""

    ANCHOR = "anchor"  # mean_b = anchor + delta_b (paper: offset relative to the sampled location)
    CUMULATIVE = "cumulative"  # mean_b = mean_{b-1} + delta_b (GaussianFormer)


class QueryEmbedding(str, Enum):
    """The learnable part of the query feature."""

    SHARED = "shared"  # one learnable vector [C] for every query (queries differ by position only)
    TABLE = "table"  # a learnable row per query index [n_queries, C] (GaussianFormer instance features)


@dataclass(frozen=True)
class CompletionConfig:
    """Options of :class:`TargetedCompletion` (the paper leaves most open; choices documented here)."""

    n_queries: int = paper.N_QUERIES
    """N_q: query budget (the sampler draws this many; the ``table`` embedding has this many rows)."""
    n_blocks: int = 4
    """N: number of completion blocks (paper: 4; 1 / 4 / 6 ablated)."""
    embed_dims: int = 128
    """C: query feature channels."""
    voxel_size: float = 0.5
    """Self-context voxel edge [m] (GaussianFormer: 0.5 m)."""
    sparse_kernel: int = 3
    """Self-context submanifold kernel size (odd)."""
    sparse_layers: int = 1
    """Sparse conv layers per block (ReLU between them); stacking widens the receptive field."""
    use_self_context: bool = True
    """False = ablation row "w/o S.A." (no sparse conv)."""
    use_cross_view: bool = True
    """False = ablation row "w/o C.A." (no deformable attention)."""
    query_embedding: QueryEmbedding = QueryEmbedding.SHARED
    """"shared" (one learnable vector) or "table" (one learnable row per query index, Q <= n_queries)."""
    pos_frequencies: int = 8
    """Fourier octaves of the anchor xyz embedding (frequencies pi * 2^k, k < pos_frequencies)."""
    pos_scale: float = 50.0
    """Metres mapped to 1 before the Fourier features (half the scene extent)."""
    attention: MultiViewDeformableAttentionConfig = field(
        default_factory=lambda: MultiViewDeformableAttentionConfig(residual=ResidualMode.CAT)
    )
    """Deformable attention options; its embed_dims must equal embed_dims."""
    ffn_ratio: int = 4
    """FFN hidden width = ffn_ratio * C (GaussianFormer: 4)."""
    dropout: float = 0.0
    """Dropout inside the FFN."""
    mean_update: MeanUpdate = MeanUpdate.ANCHOR
    """"anchor" (offset from the sampled location) or "cumulative" (GaussianFormer)."""
    unit_xyz: tuple[float, float, float] = (2.0, 2.0, 0.5)
    """Bound of the mean residual per world axis [m]: delta = tanh(.) * unit_xyz (GaussianFormer's)."""
    scale_range: tuple[float, float] = (0.02, 1.0)
    """Scales = min + sigmoid(.) * (max - min) [m]."""
    init_scale: float = 0.25
    """Scale [m] of the queries before the first block (sets their first key points)."""
    init_opacity: float = 0.1
    """Head bias so the first predicted opacities start near this value."""
    pixel_level: bool = False
    """Also attend to the pixel branch's full-resolution features (FocusGS passes them as the first level,
    through a 1x1 conv to the backbone's channels; ``attention.num_levels`` counts it). Without it the queries
    see the images only through the backbone's stride-4 (and coarser) features, so G_comp cannot be sharper
    than those; the pixel branch's features carry its RGB skip conv when that is on."""

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("n_queries", "n_blocks", "embed_dims", "sparse_layers", "pos_frequencies", "ffn_ratio"):
            check_positive_int(name, getattr(self, name))
        check_finite_float("voxel_size", self.voxel_size, minimum=0.0, strict=True)
        k = check_positive_int("sparse_kernel", self.sparse_kernel)
        if k % 2 == 0:
            raise ValueError(f"sparse_kernel: expected an odd kernel size, got {k}")
        check_finite_float("pos_scale", self.pos_scale, minimum=0.0, strict=True)
        if self.attention.embed_dims != self.embed_dims:
            raise ValueError(f"attention.embed_dims: must equal embed_dims={self.embed_dims}, "
                             f"got {self.attention.embed_dims}")
        p = check_finite_float("dropout", self.dropout, minimum=0.0)
        if p >= 1:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {p}")
        for i, u in enumerate(self.unit_xyz):
            check_finite_float(f"unit_xyz[{i}]", u, minimum=0.0, strict=True)
        lo, hi = self.scale_range
        check_finite_float("scale_range[0]", lo, minimum=0.0, strict=True)
        if not hi > lo:
            raise ValueError(f"scale_range: expected min < max, got {self.scale_range!r}")
        check_finite_float("init_scale", self.init_scale, minimum=0.0, strict=True)
        op = check_finite_float("init_opacity", self.init_opacity, minimum=0.0, strict=True)
        if op >= 1:
            raise ValueError(f"init_opacity: expected a value in (0, 1), got {op}")


SelfContextFactory = Callable[[int, int, float], nn.Module]
"""(channels, kernel_size, voxel_size) -> module with forward(positions [Q, 3], features [Q, C]) -> [Q, C]."""


def fourier_features(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """[..., 3] -> [..., 3 + 6 F]: x, sin(pi 2^k x), cos(pi 2^k x) for k < F."""
    freqs = math.pi * 2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)
    ang = (x[..., None] * freqs).flatten(-2)
    return torch.cat([x, torch.sin(ang), torch.cos(ang)], dim=-1)


def _linear_relu_ln(in_dims: int, dims: int, loops: int) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for _ in range(loops):
        layers += [nn.Linear(in_dims, dims), nn.ReLU(inplace=True), nn.Linear(dims, dims), nn.ReLU(inplace=True),
                   nn.LayerNorm(dims)]
        in_dims = dims
    return layers


class AnchorEmbedding(nn.Module):
    """Embedding [Q, C] of a query's geometry: MLP(Fourier(xyz / pos_scale)) + Linear(log s) + Linear(q)."""

    def __init__(self, config: CompletionConfig) -> None:
        super().__init__()
        C, F_ = config.embed_dims, config.pos_frequencies
        self.pos_scale, self.frequencies = config.pos_scale, F_
        self.xyz = nn.Sequential(nn.Linear(3 + 6 * F_, C), nn.ReLU(inplace=True), nn.LayerNorm(C))
        self.scale = nn.Linear(3, C)
        self.rot = nn.Linear(4, C)
        self.out = nn.Sequential(nn.Linear(C, C), nn.ReLU(inplace=True), nn.LayerNorm(C))

    def forward(self, means, scales, quats_wxyz) -> torch.Tensor:
        pos = self.xyz(fourier_features(means / self.pos_scale, self.frequencies))
        q = nn.functional.normalize(quats_wxyz, dim=-1)
        return self.out(pos + self.scale(torch.log(scales)) + self.rot(q))


class SelfContext(nn.Module):
    """``sparse_layers`` sparse convs (ReLU between) over the queries' voxels; the voxel geometry is shared."""

    def __init__(self, config: CompletionConfig, factory: SelfContextFactory | None) -> None:
        super().__init__()
        C, k, vs = config.embed_dims, config.sparse_kernel, config.voxel_size
        self.voxel_size, self.kernel = vs, k
        self.custom = factory is not None
        if factory is None:
            factory = lambda c, kk, v: SparseConv3d(c, c, kk, voxel_size=v)  # noqa: E731
        self.convs = nn.ModuleList(factory(C, k, vs) for _ in range(config.sparse_layers))

    def forward(self, positions: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        geometry = positions
        if not self.custom:
            geometry = build_voxel_geometry(positions.detach(), voxel_size=self.voxel_size, kernel_sizes=(self.kernel,))
        x = features
        for i, conv in enumerate(self.convs):
            x = conv(geometry, x)
            if i + 1 < len(self.convs):
                x = torch.relu(x)
        return x


class FFN(nn.Module):
    """x -> Linear(in, rC) -> ReLU -> Linear(rC, C) + identity (a Linear when in != C: AsymmetricFFN)."""

    def __init__(self, in_dims: int, dims: int, ratio: int, dropout: float) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(in_dims, ratio * dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                  nn.Linear(ratio * dims, dims), nn.Dropout(dropout))
        self.identity = nn.Identity() if in_dims == dims else nn.Linear(in_dims, dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.identity(x) + self.body(x)


class StructuralCompensation(nn.Module):
    """Decode Gaussians from (feature + anchor embedding): bounded residual mean, the rest regressed directly.

    Head layout (14): delta mean (3) | scale (3) | quaternion wxyz (4) | opacity (1) | rgb (3).
    """

    def __init__(self, config: CompletionConfig) -> None:
        super().__init__()
        C = config.embed_dims
        self.mlp = nn.Sequential(*_linear_relu_ln(C, C, 2))
        self.head = nn.Linear(C, 14)
        self.register_buffer("unit_xyz", torch.tensor(config.unit_xyz), persistent=False)
        self.scale_range = config.scale_range
        lo, hi = config.scale_range
        frac = min(max((config.init_scale - lo) / (hi - lo), 1e-3), 1 - 1e-3)
        with torch.no_grad():  # start near identity rotation, init_scale and init_opacity
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            self.head.bias[3:6] = math.log(frac / (1 - frac))
            self.head.bias[6] = 1.0
            self.head.bias[10] = math.log(config.init_opacity / (1 - config.init_opacity))

    def forward(self, features, embed, origin_means) -> Gaussians:
        out = self.head(self.mlp(features + embed))
        with torch.autocast(device_type=out.device.type, enabled=False):  # Gaussians in full precision
            return self._decode(out.to(origin_means.dtype), origin_means)

    def _decode(self, out, origin_means) -> Gaussians:
        lo, hi = self.scale_range
        means = origin_means + torch.tanh(out[:, 0:3]) * self.unit_xyz.to(out.dtype)
        scales = lo + (hi - lo) * torch.sigmoid(out[:, 3:6])
        quats = nn.functional.normalize(out[:, 6:10], dim=-1)
        return Gaussians(means=means, quats=quats, scales=scales, opacities=torch.sigmoid(out[:, 10]),
                         colors=torch.sigmoid(out[:, 11:14]))


class CompletionBlock(nn.Module):
    """[self-context -> norm] -> [deformable attention] -> FFN -> norm -> structural compensation."""

    def __init__(self, config: CompletionConfig, factory: SelfContextFactory | None) -> None:
        super().__init__()
        C = config.embed_dims
        self.self_context = SelfContext(config, factory) if config.use_self_context else None
        self.norm_sc = nn.LayerNorm(C) if config.use_self_context else None
        self.attention = MultiViewDeformableAttention(config.attention) if config.use_cross_view else None
        in_dims = config.attention.out_dims if config.use_cross_view else C
        self.ffn = FFN(in_dims, C, config.ffn_ratio, config.dropout)
        self.norm_ffn = nn.LayerNorm(C)
        self.compensation = StructuralCompensation(config)
        self.mean_update = config.mean_update

    def forward(self, features, state: Gaussians, embed, cams: dict, anchors: torch.Tensor
                ) -> tuple[torch.Tensor, Gaussians]:
        """``(new query features [Q, C], the queries' new Gaussians)``; ``state`` holds the current
        means/scales/rotations of the queries, ``anchors`` [Q, 3] their anchors (origin of ``mean_update="anchor"``)."""
        if self.self_context is not None:
            # Residual around the conv (GaussianFormer replaces the feature); it keeps "w/o S.A." a clean cut.
            features = self.norm_sc(features + self.self_context(state.means, features))
        x = features
        if self.attention is not None:
            x = self.attention(x, state.means, state.scales, state.quats, pos_embed=embed, **cams)
        features = self.norm_ffn(self.ffn(x))
        origin = anchors if self.mean_update is MeanUpdate.ANCHOR else state.means
        # The compensation sees the embedding of the geometry the block attended from.
        return features, self.compensation(features, embed, origin)


@dataclass
class CompletionOutput:
    """Result of :class:`TargetedCompletion`.

    Attributes:
        gaussians: G_comp after the last block, N = Q.
        blocks: G_comp after each block (for optional deep supervision), length n_blocks.
        features: final query features [Q, C].
        union: G_base U G_comp (base first) when ``base`` was given, else None.
    """

    gaussians: Gaussians
    blocks: list[Gaussians]
    features: torch.Tensor
    union: Gaussians | None = None


class TargetedCompletion(nn.Module):
    """Targeted structure completion: anchors [Q, 3] + image features -> Q completion Gaussians.

    forward(anchors [Q, 3] (world, m), feature_maps (L x [V, C_v, H_l, W_l]), Ks [V, 3, 3], viewmats [V, 4, 4],
    image_size=(H, W) pixels of the images ``Ks`` refer to, base=Gaussians | None) -> :class:`CompletionOutput`.

    ``self_context_factory`` replaces the default :class:`focusgs_warp.ops.sparse_conv.SparseConv3d`
    (called as factory(C, kernel_size, voxel_size); its modules get forward(positions, features)).
    """

    def __init__(self, config: CompletionConfig | None = None, *,
                 self_context_factory: SelfContextFactory | None = None) -> None:
        super().__init__()
        self.config = config = config or CompletionConfig()
        if not isinstance(config, CompletionConfig):
            raise TypeError(f"config: expected CompletionConfig, got {type(config).__name__}")
        C = config.embed_dims
        rows = 1 if config.query_embedding is QueryEmbedding.SHARED else config.n_queries
        self.query_feature = nn.Parameter(torch.randn(rows, C) * 0.02)
        self.anchor_embed = AnchorEmbedding(config)
        self.blocks = nn.ModuleList(CompletionBlock(config, self_context_factory) for _ in range(config.n_blocks))

    def initial_state(self, anchors: torch.Tensor) -> Gaussians:
        """Queries before block 1: at the anchors, isotropic init_scale, identity rotation, opacity init_opacity."""
        Q, cfg = anchors.shape[0], self.config
        quats = anchors.new_zeros(Q, 4)
        quats[:, 0] = 1.0
        return Gaussians(means=anchors, quats=quats, scales=anchors.new_full((Q, 3), cfg.init_scale),
                         opacities=anchors.new_full((Q,), cfg.init_opacity), colors=anchors.new_full((Q, 3), 0.5))

    def forward(self, anchors, feature_maps, Ks, viewmats, *, image_size, base: Gaussians | None = None):
        cfg = self.config
        check_tensor("anchors", anchors, ("Q", 3), dtype=(torch.float32, torch.float64), finite=True)
        Q = anchors.shape[0]
        if cfg.query_embedding is QueryEmbedding.TABLE and Q > cfg.n_queries:
            raise ValueError(f"anchors: at most n_queries={cfg.n_queries} queries with the table embedding, got {Q}")
        if base is not None and not isinstance(base, Gaussians):
            raise TypeError(f"base: expected Gaussians or None, got {type(base).__name__}")
        state = self.initial_state(anchors)
        rows = self.query_feature if cfg.query_embedding is QueryEmbedding.TABLE else self.query_feature.expand(Q, -1)
        embed = self.anchor_embed(state.means, state.scales, state.quats)
        # Query = learnable embedding + positional embedding of its anchor (so the self-context sees positions).
        features = rows[:Q].to(anchors.dtype) + embed
        cams = {"feature_maps": feature_maps, "Ks": Ks, "viewmats": viewmats, "image_size": image_size}
        outputs = []
        for i, block in enumerate(self.blocks):
            if i > 0:
                embed = self.anchor_embed(state.means, state.scales, state.quats)
            features, state = block(features, state, embed, cams, anchors)
            outputs.append(state)
        union = None if base is None else Gaussians.cat([base, state])
        return CompletionOutput(gaussians=state, blocks=outputs, features=features, union=union)
