"""Omni-Scene-like dense volume branch ("Volume Builder": triplane transformer + volume decoder).

The comparison row our Gaussian-count and latency claims are measured against
(reference/protocols_and_baselines.md sec. 1.3). World frame: key-frame ego/LiDAR frame (x right, y forward,
z up, metres; docs/conventions.md). Grid ``(H, W, Z)``: H cells along y, W along x, Z along z over
``pc_range = (x_min, y_min, z_min, x_max, y_max, z_max)``. Three planes (TPV): HW ``[H, W]``, ZH ``[Z, H]``,
WZ ``[W, Z]``, each a learnable embedding plus a learned per-axis positional encoding.

Pipeline, one scene per call:
1. Projection-based fusion: pixel-Gaussian features whose centres lie in ``pc_range`` are scatter-mean'ed
   onto each plane, passed through a 3x3 conv per plane and added to the plane queries.
2. ``n_layers`` layers of [cross-plane hybrid attention -> norm -> image cross-attention (first
   ``n_cross_layers`` layers only) -> norm -> FFN -> norm].
3. Decoder: voxel feature = HW[h, w] + ZH[z, h] + WZ[w, z] for all H x W x Z voxels, MLP (C -> 2C Softplus
   -> C), Linear to ``gaussians_per_voxel`` x 14 (Omni-Scene layout mean 3 | rgb 3 | opacity 1 | quat 4 |
   scale 3). means = voxel centre + tanh(.) * 2 voxel size; scales = sigmoid(.) * 2 voxel size (per axis);
   opacity and rgb sigmoid. Chunked over rows of H to bound memory (optionally checkpointed in training).

Simplifications against Omni-Scene / TPVFormer (stated honestly):
- Image cross-attention uses :class:`MultiViewAggregation` (GaussianFormer-style): each plane query's key
  points are its pillar points plus learned, bounded 3D offsets (TPVFormer learns 2D image-plane offsets),
  projected into every camera with a joint masked softmax over cameras x levels x points (TPVFormer: softmax
  per camera, then the average over the cameras that see the query). Points per plane follow TPVFormer:
  pillars of (8, 16, 16) points and (16, 32, 32) key points for (HW, ZH, WZ).
- Hybrid cross-plane attention: an mmcv-style deformable attention with the three planes as its three
  "levels"; reference points are the query's pillar anchors projected onto each plane, learned 2D offsets
  (in cells), softmax over planes x points per head. The anchor/point counts are configurable and not
  checked against TPVFormer's exact split.
- The positional encoding is learned per axis (h, w, z embeddings of ``pos_dims`` channels concatenated;
  the axis a plane lacks gets one learned token), standing in for TPVFormer's positional encoding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from focusgs_warp import paper
from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.config import check_fields
from focusgs_warp.model.deformable_attention import (
    MultiViewAggregation,
    MultiViewDeformableAttentionConfig,
    check_cameras,
)
from focusgs_warp.model.gaussians import Gaussians

PLANES = ("hw", "zh", "wz")


@dataclass(frozen=True)
class VolumeBranchConfig:
    """Options of :class:`VolumeBranch` (defaults: Omni-Scene 224x400 nuScenes config)."""

    grid: tuple[int, int, int] = (192, 192, 16)
    """(H, W, Z): cells along y, x, z."""
    pc_range: tuple[float, float, float, float, float, float] = (-50.0, -50.0, -3.0, 50.0, 50.0, 12.0)
    """(x_min, y_min, z_min, x_max, y_max, z_max) in metres."""
    channels: int = 128
    """C: plane feature channels (= image feature channels after ``value_channels``)."""
    gaussians_per_voxel: int = 3
    """Gaussians decoded per voxel."""
    n_layers: int = 3
    """Triplane encoder layers."""
    n_cross_layers: int = 2
    """The first n_cross_layers layers also cross-attend to the images (Omni-Scene: 2 of 3)."""
    num_heads: int = 8
    """Heads of the hybrid attention and groups of the image cross-attention."""
    num_levels: int = 1
    """Image feature levels (Omni-Scene: the stride-4 level only)."""
    pillar_points: tuple[int, int, int] = (8, 16, 16)
    """Pillar anchors per query for (HW, ZH, WZ) image cross-attention."""
    image_points: tuple[int, int, int] = (16, 32, 32)
    """Key points per query for (HW, ZH, WZ); multiples of pillar_points."""
    offset_voxels: float = 2.0
    """Learned 3D key-point offsets are bounded by offset_voxels voxel sizes per axis."""
    hybrid_anchors: int = 4
    """Pillar anchors per query in the hybrid cross-plane attention."""
    hybrid_points: int = 8
    """Sampling points per query, head and plane in the hybrid attention."""
    ffn_dims: int = 256
    """FFN hidden width."""
    dropout: float = 0.1
    """Dropout in attention outputs and the FFN."""
    pos_dims: tuple[int, int, int] = (48, 48, 32)
    """Channels of the (h, w, z) positional embeddings; must sum to channels."""
    pixel_feature_channels: int | None = 128
    """Channels of the pixel-Gaussian features fused onto the planes (None = no fusion)."""
    value_channels: int | None = None
    """Image feature channels when they differ from channels (adds a 1x1 projection)."""
    use_camera_embed: bool = True
    """Condition the image cross-attention weights on a camera embedding."""
    num_cams: int = paper.NUM_VIEWS
    """Views expected when use_camera_embed is False."""
    decoder_chunk: int = 1 << 16
    """Voxels decoded per chunk (rounded to whole rows of W x Z voxels)."""
    decoder_checkpoint: bool = False
    """Recompute decoder chunks in backward instead of storing their activations."""

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("grid", "pillar_points", "image_points", "pos_dims"):
            for i, v in enumerate(getattr(self, name)):
                check_positive_int(f"{name}[{i}]", v)
        for i in range(3):
            lo = check_finite_float(f"pc_range[{i}]", self.pc_range[i])
            if not check_finite_float(f"pc_range[{i + 3}]", self.pc_range[i + 3]) > lo:
                raise ValueError(f"pc_range: expected max > min on axis {'xyz'[i]}, got {self.pc_range!r}")
        for name in ("channels", "gaussians_per_voxel", "n_layers", "num_heads", "num_levels", "hybrid_anchors",
                     "hybrid_points", "ffn_dims", "num_cams", "decoder_chunk"):
            check_positive_int(name, getattr(self, name))
        check_positive_int("n_cross_layers", self.n_cross_layers, minimum=0)
        if self.n_cross_layers > self.n_layers:
            raise ValueError(f"n_cross_layers: expected <= n_layers={self.n_layers}, got {self.n_cross_layers}")
        if self.channels % self.num_heads:
            raise ValueError(f"num_heads: must divide channels={self.channels}, got {self.num_heads}")
        if sum(self.pos_dims) != self.channels:
            raise ValueError(f"pos_dims: must sum to channels={self.channels}, got {self.pos_dims!r}")
        for i, (n, a) in enumerate(zip(self.image_points, self.pillar_points)):
            if n % a:
                raise ValueError(f"image_points[{i}]: expected a multiple of pillar_points[{i}]={a}, got {n}")
        check_finite_float("offset_voxels", self.offset_voxels, minimum=0.0)
        p = check_finite_float("dropout", self.dropout, minimum=0.0)
        if p >= 1:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {p}")
        for name in ("pixel_feature_channels", "value_channels"):
            if getattr(self, name) is not None:
                check_positive_int(name, getattr(self, name))

    @classmethod
    def for_tests(cls, **overrides) -> "VolumeBranchConfig":
        """A CPU-test-sized config (8 x 8 x 4 grid over 8 x 8 x 3 m, 16 channels); not the ``omni_like`` row at
        the "tiny" scale (``configs/row/omni_like.yaml``), whose volume is 48 x 48 x 16."""
        kw = dict(grid=(8, 8, 4), pc_range=(-4.0, -4.0, -1.0, 4.0, 4.0, 2.0), channels=16, n_layers=2, n_cross_layers=1,
                  num_heads=2, pillar_points=(2, 2, 2), image_points=(4, 4, 4), hybrid_anchors=2, hybrid_points=2,
                  ffn_dims=32, dropout=0.0, pos_dims=(6, 6, 4), pixel_feature_channels=8, decoder_chunk=64)
        kw.update(overrides)
        return cls(**kw)

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        """Voxel edge (x, y, z) in metres (Omni-Scene default: 0.521, 0.521, 0.9375)."""
        H, W, Z = self.grid
        r = self.pc_range
        return ((r[3] - r[0]) / W, (r[4] - r[1]) / H, (r[5] - r[2]) / Z)

    @property
    def num_voxels(self) -> int:
        return math.prod(self.grid)

    @property
    def num_gaussians(self) -> int:
        """Volume Gaussians, fixed by the config: H * W * Z * gaussians_per_voxel."""
        return self.num_voxels * self.gaussians_per_voxel


def volume_gaussian_count(config: VolumeBranchConfig) -> int:
    """Gaussians the volume branch emits (1,769,472 at 192 x 192 x 16 x 3), without building it."""
    return config.num_gaussians


def plane_query_points(grid, plane: str, anchors: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """Normalised (h, w, z) in (0, 1) of each plane query's pillar anchors, [Q_plane, anchors, 3].

    HW query (h, w): pillar along z; ZH query (z, h): along w; WZ query (w, z): along h. Queries are ordered
    row-major over the plane's (rows, cols), matching its ``[rows, cols]`` feature map.
    """
    H, W, Z = grid
    c = lambda n: (torch.arange(n, device=device, dtype=dtype) + 0.5) / n  # noqa: E731
    a = c(anchors)
    if plane == "hw":
        h, w, z = torch.meshgrid(c(H), c(W), a, indexing="ij")
    elif plane == "zh":
        z, h, w = torch.meshgrid(c(Z), c(H), a, indexing="ij")
    elif plane == "wz":
        w, z, h = torch.meshgrid(c(W), c(Z), a, indexing="ij")
    else:
        raise ValueError(f"plane: expected one of {PLANES}, got {plane!r}")
    return torch.stack([h, w, z], dim=-1).reshape(-1, anchors, 3)


def plane_uv(points_hwz: torch.Tensor, plane: str) -> torch.Tensor:
    """grid_sample (x, y) in [0, 1] of normalised (h, w, z) points on a plane's [rows, cols] map."""
    h, w, z = points_hwz.unbind(-1)
    x, y = {"hw": (w, h), "zh": (h, z), "wz": (z, w)}[plane]
    return torch.stack([x, y], dim=-1)


def fuse_pixel_features(config: VolumeBranchConfig, means: torch.Tensor, features: torch.Tensor) -> list[torch.Tensor]:
    """Scatter-mean pixel-Gaussian ``features [N, Cp]`` with centres ``means [N, 3]`` onto the planes.

    Returns [Cp, H, W], [Cp, Z, H], [Cp, W, Z] (cells nobody falls into are 0). Only centres with
    min <= p < max on every axis contribute.
    """
    H, W, Z = config.grid
    r = means.new_tensor(config.pc_range)
    p = means.detach()
    inside = ((p >= r[:3]) & (p < r[3:])).all(-1)
    p, f = p[inside], features[inside]
    cell = ((p - r[:3]) / (r[3:] - r[:3]) * p.new_tensor([W, H, Z])).floor().long()
    # Rounding can put a point just below max into cell n; it belongs to cell n-1.
    cell = torch.minimum(cell, cell.new_tensor([W - 1, H - 1, Z - 1]))
    w, h, z = cell.unbind(-1)
    out = []
    for index, (rows, cols) in ((h * W + w, (H, W)), (z * H + h, (Z, H)), (w * Z + z, (W, Z))):
        sums = f.new_zeros(rows * cols, f.shape[1]).index_add(0, index, f)
        counts = f.new_zeros(rows * cols).index_add(0, index, torch.ones_like(f[:, 0]))
        out.append((sums / counts.clamp(min=1)[:, None]).T.reshape(-1, rows, cols))
    return out


class HybridPlaneAttention(nn.Module):
    """Deformable attention of every plane query over the three planes (mmcv style, planes = levels)."""

    def __init__(self, config: VolumeBranchConfig) -> None:
        super().__init__()
        C, nh, P = config.channels, config.num_heads, config.hybrid_points
        self.heads, self.points, self.anchors, self.grid = nh, P, config.hybrid_anchors, config.grid
        self.value_proj = nn.Linear(C, C)
        self.offsets = nn.Linear(C, nh * 3 * P * 2)
        self.weights = nn.Linear(C, nh * 3 * P)
        self.output_proj = nn.Linear(C, C)
        self.drop = nn.Dropout(config.dropout)
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():  # mmcv init: head h points along angle 2 pi h / heads, growing with the point index
            ang = torch.arange(nh) * (2 * math.pi / nh)
            dirs = torch.stack([ang.cos(), ang.sin()], -1)
            dirs = dirs / dirs.abs().max(-1, keepdim=True)[0]
            bias = dirs[:, None, None, :] * torch.arange(1, P + 1)[None, None, :, None].float()
            self.offsets.bias.copy_(bias.expand(nh, 3, P, 2).reshape(-1))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, queries: list[torch.Tensor], pos: list[torch.Tensor]) -> list[torch.Tensor]:
        """queries / pos: per plane [rows * cols, C] -> updated queries (residual added)."""
        H, W, Z = self.grid
        shapes = {"hw": (H, W), "zh": (Z, H), "wz": (W, Z)}
        nh, P = self.heads, self.points
        x = torch.cat(queries, 0)
        q = x + torch.cat(pos, 0)
        Qt, C = x.shape
        kw = {"device": x.device, "dtype": x.dtype}
        refs = torch.cat([plane_query_points(self.grid, p, self.anchors, **kw) for p in PLANES])
        refs = refs[:, torch.arange(P, device=x.device) % self.anchors]  # [Qt, P, 3]: point i uses anchor i % A
        off = self.offsets(q).reshape(Qt, nh, 3, P, 2)
        attn = torch.softmax(self.weights(q).reshape(Qt, nh, 3 * P), -1).reshape(Qt, nh, 3, P)
        values = self.value_proj(x).split([t.shape[0] for t in queries], 0)
        out = x.new_zeros(nh, C // nh, Qt)
        for i, plane in enumerate(PLANES):
            rows, cols = shapes[plane]
            loc = plane_uv(refs, plane)[:, None] + off[:, :, i] / off.new_tensor([cols, rows])  # [Qt, nh, P, 2]
            grid = (2 * loc - 1).permute(1, 0, 2, 3)  # [nh, Qt, P, 2]
            vmap = values[i].T.reshape(nh, C // nh, rows, cols)
            s = F.grid_sample(vmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            out = out + torch.einsum("hdqp,qhp->hdq", s, attn[:, :, i])
        out = x + self.drop(self.output_proj(out.reshape(C, Qt).T))
        return list(out.split([t.shape[0] for t in queries], 0))


class PlaneImageCrossAttention(nn.Module):
    """Image cross-attention of plane queries: pillar key points (+ bounded learned 3D offsets) in all cameras."""

    def __init__(self, config: VolumeBranchConfig) -> None:
        super().__init__()
        self.config = config
        att = MultiViewDeformableAttentionConfig(
            embed_dims=config.channels, num_groups=config.num_heads, num_levels=config.num_levels, num_learnable=0,
            use_camera_embed=config.use_camera_embed, num_cams=config.num_cams, value_channels=config.value_channels,
        )
        self.offsets = nn.ModuleList(nn.Linear(config.channels, n * 3) for n in config.image_points)
        self.aggregations = nn.ModuleList(MultiViewAggregation(att, num_points=n) for n in config.image_points)
        self.drop = nn.Dropout(config.dropout)
        r = config.pc_range
        self.register_buffer("lo", torch.tensor(r[:3]), persistent=False)
        self.register_buffer("extent", torch.tensor([r[3] - r[0], r[4] - r[1], r[5] - r[2]]), persistent=False)

    def forward(self, queries, pos, feature_maps, Ks, viewmats, image_size):
        cfg = self.config
        dtype = queries[0].dtype
        cells = torch.tensor([cfg.grid[1], cfg.grid[0], cfg.grid[2]], dtype=dtype, device=self.extent.device)
        bound = self.extent.to(dtype) / cells * cfg.offset_voxels  # offset_voxels voxel sizes per axis (x, y, z)
        out = []
        for i, plane in enumerate(PLANES):
            x, q = queries[i], queries[i] + pos[i]
            A, n = cfg.pillar_points[i], cfg.image_points[i]
            hwz = plane_query_points(cfg.grid, plane, A, device=x.device, dtype=x.dtype)
            xyz = self.lo.to(x.dtype) + hwz[..., [1, 0, 2]] * self.extent.to(x.dtype)  # (h, w, z) -> world (x, y, z)
            pts = xyz.repeat_interleave(n // A, dim=1)  # [Q, n, 3]
            pts = pts + torch.tanh(self.offsets[i](q)).reshape(-1, n, 3) * bound
            agg = self.aggregations[i](x, pts, feature_maps, Ks, viewmats, image_size=image_size, pos_embed=pos[i])
            out.append(x + self.drop(agg))
        return out


class TriplaneLayer(nn.Module):
    """hybrid attention -> norm -> [image cross-attention -> norm] -> FFN -> norm (norms shared by the planes)."""

    def __init__(self, config: VolumeBranchConfig, *, cross: bool) -> None:
        super().__init__()
        C = config.channels
        self.hybrid = HybridPlaneAttention(config)
        self.norm1 = nn.LayerNorm(C)
        self.cross = PlaneImageCrossAttention(config) if cross else None
        self.norm2 = nn.LayerNorm(C) if cross else None
        self.ffn = nn.Sequential(nn.Linear(C, config.ffn_dims), nn.ReLU(inplace=True), nn.Dropout(config.dropout),
                                 nn.Linear(config.ffn_dims, C), nn.Dropout(config.dropout))
        self.norm3 = nn.LayerNorm(C)

    def forward(self, queries, pos, cams: dict):
        queries = [self.norm1(t) for t in self.hybrid(queries, pos)]
        if self.cross is not None:
            queries = [self.norm2(t) for t in self.cross(queries, pos, **cams)]
        return [self.norm3(t + self.ffn(t)) for t in queries]


class VolumeDecoder(nn.Module):
    """Triplane -> per-voxel Gaussians, chunked over rows of H (order h, w, z, gaussian)."""

    def __init__(self, config: VolumeBranchConfig) -> None:
        super().__init__()
        C, g = config.channels, config.gaussians_per_voxel
        self.config = config
        self.mlp = nn.Sequential(nn.Linear(C, 2 * C), nn.Softplus(), nn.Linear(2 * C, C))
        self.head = nn.Linear(C, g * 14)

    def _rows(self, h0: int, h1: int, hw, zh, wz):
        """Raw Gaussian parameters [(h1 - h0) W Z g, 14] for rows h0..h1."""
        f = hw[h0:h1, :, None, :] + zh.permute(1, 0, 2)[h0:h1, None, :, :] + wz[None]  # [hc, W, Z, C]
        return self.head(self.mlp(f)).reshape(-1, 14)

    def centres(self, h0: int, h1: int, *, device, dtype) -> torch.Tensor:
        """World voxel centres [(h1 - h0) W Z, 3] for rows h0..h1."""
        _, W, Z = self.config.grid
        r, vs = self.config.pc_range, self.config.voxel_size
        ar = lambda n, s: torch.arange(s, n, device=device, dtype=dtype) + 0.5  # noqa: E731
        h, w, z = torch.meshgrid(ar(h1, h0), ar(W, 0), ar(Z, 0), indexing="ij")
        return torch.stack([r[0] + w * vs[0], r[1] + h * vs[1], r[2] + z * vs[2]], -1).reshape(-1, 3)

    def forward(self, hw: torch.Tensor, zh: torch.Tensor, wz: torch.Tensor) -> Gaussians:
        """hw [H, W, C], zh [Z, H, C], wz [W, Z, C] -> Gaussians with N = H W Z g."""
        cfg = self.config
        H, W, Z = cfg.grid
        rows = max(1, cfg.decoder_chunk // (W * Z))
        use_ckpt = cfg.decoder_checkpoint and torch.is_grad_enabled()
        raws = []
        for h0 in range(0, H, rows):
            h1 = min(H, h0 + rows)
            if use_ckpt:
                raws.append(checkpoint(self._rows, h0, h1, hw, zh, wz, use_reentrant=False))
            else:
                raws.append(self._rows(h0, h1, hw, zh, wz))
        raw = torch.cat(raws, 0)
        with torch.autocast(device_type=raw.device.type, enabled=False):  # Gaussians in full precision
            return self._decode(raw.to(torch.promote_types(raw.dtype, torch.float32)))

    def _decode(self, raw: torch.Tensor) -> Gaussians:
        cfg = self.config
        H = cfg.grid[0]
        g = cfg.gaussians_per_voxel
        vs2 = 2.0 * raw.new_tensor(cfg.voxel_size)
        centres = self.centres(0, H, device=raw.device, dtype=raw.dtype).repeat_interleave(g, 0)
        return Gaussians(
            means=centres + torch.tanh(raw[:, 0:3]) * vs2,
            colors=torch.sigmoid(raw[:, 3:6]),
            opacities=torch.sigmoid(raw[:, 6]),
            quats=F.normalize(raw[:, 7:11], dim=-1),
            scales=torch.sigmoid(raw[:, 11:14]) * vs2,
        )


@dataclass
class VolumeBranchOutput:
    """Result of :class:`VolumeBranch`.

    Attributes:
        gaussians: volume Gaussians, N = H W Z g, ordered (h, w, z, gaussian).
        planes: final triplane features hw [H, W, C], zh [Z, H, C], wz [W, Z, C].
    """

    gaussians: Gaussians
    planes: tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class VolumeBranch(nn.Module):
    """Omni-Scene-like triplane volume branch (see the module docstring).

    forward(feature_maps (L x [V, C_v, H_l, W_l]), Ks [V, 3, 3], viewmats [V, 4, 4], image_size=(H, W) pixels,
    pixel_means [N, 3] | None, pixel_features [N, Cp] | None) -> :class:`VolumeBranchOutput`.
    """

    def __init__(self, config: VolumeBranchConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or VolumeBranchConfig()
        if not isinstance(config, VolumeBranchConfig):
            raise TypeError(f"config: expected VolumeBranchConfig, got {type(config).__name__}")
        H, W, Z = config.grid
        C = config.channels
        ph, pw, pz = config.pos_dims
        self.embed = nn.ParameterDict({
            "hw": nn.Parameter(torch.randn(H * W, C)), "zh": nn.Parameter(torch.randn(Z * H, C)),
            "wz": nn.Parameter(torch.randn(W * Z, C)),
        })
        self.pos = nn.ParameterDict({
            "h": nn.Parameter(torch.randn(H, ph)), "w": nn.Parameter(torch.randn(W, pw)),
            "z": nn.Parameter(torch.randn(Z, pz)), "no_h": nn.Parameter(torch.randn(ph)),
            "no_w": nn.Parameter(torch.randn(pw)), "no_z": nn.Parameter(torch.randn(pz)),
        })
        self.fusion = None
        if config.pixel_feature_channels is not None:
            self.fusion = nn.ModuleList(nn.Conv2d(config.pixel_feature_channels, C, 3, padding=1) for _ in PLANES)
        self.layers = nn.ModuleList(
            TriplaneLayer(config, cross=i < config.n_cross_layers) for i in range(config.n_layers)
        )
        self.decoder = VolumeDecoder(config)

    def positional_encoding(self) -> list[torch.Tensor]:
        """Per plane [rows * cols, C]: (h, w, z) embeddings concatenated; a plane's missing axis uses a token."""
        H, W, Z = self.config.grid
        p = self.pos

        def grid2(a, b, ea, eb, missing, order):
            parts = {ea[0]: p[ea[0]][:, None, :].expand(a, b, -1), eb[0]: p[eb[0]][None, :, :].expand(a, b, -1),
                     missing: p["no_" + missing].expand(a, b, -1)}
            return torch.cat([parts[k] for k in order], -1).reshape(a * b, -1)

        return [grid2(H, W, "h", "w", "z", "hwz"), grid2(Z, H, "z", "h", "w", "hwz"), grid2(W, Z, "w", "z", "h", "hwz")]

    def _fuse(self, queries, pixel_means, pixel_features):
        cfg = self.config
        dims: dict[str, int] = {}
        check_tensor("pixel_means", pixel_means, ("N", 3), dims=dims)
        check_tensor("pixel_features", pixel_features, ("N", cfg.pixel_feature_channels), dims=dims)
        maps = fuse_pixel_features(cfg, pixel_means, pixel_features.to(queries[0].dtype))
        return [q + conv(m[None])[0].flatten(1).T for q, conv, m in zip(queries, self.fusion, maps)]

    def forward(self, feature_maps, Ks, viewmats, *, image_size, pixel_means=None, pixel_features=None):
        cfg = self.config
        dims: dict[str, int] = {}
        channels = cfg.channels if cfg.value_channels is None else cfg.value_channels
        check_cameras(feature_maps, Ks, viewmats, image_size, num_levels=cfg.num_levels, channels=channels, dims=dims)
        if (pixel_means is None) != (pixel_features is None):
            raise ValueError("pixel_means, pixel_features: pass both or neither")
        dtype = feature_maps[0].dtype
        queries = [self.embed[k].to(dtype) for k in PLANES]
        pos = [t.to(dtype) for t in self.positional_encoding()]
        if pixel_means is not None:
            if self.fusion is None:
                raise ValueError("pixel_features: this config has pixel_feature_channels=None (no fusion)")
            queries = self._fuse(queries, pixel_means, pixel_features)
        cams = {"feature_maps": feature_maps, "Ks": Ks, "viewmats": viewmats, "image_size": tuple(image_size)}
        for layer in self.layers:
            queries = layer(queries, pos, cams)
        H, W, Z = cfg.grid
        planes = (queries[0].reshape(H, W, -1), queries[1].reshape(Z, H, -1), queries[2].reshape(W, Z, -1))
        return VolumeBranchOutput(gaussians=self.decoder(*planes), planes=planes)
