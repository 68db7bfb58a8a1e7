"""Pixel-aligned base Gaussians G_base (Omni-Scene's "pixel decorator", paper Sec. 3.1).

Pipeline (reference/protocols_and_baselines.md 1.2): stride-4 features -> 3x3 conv, bilinear upsample to
the input resolution, GELU -> + learnable per-camera embedding + Linear(6 -> C) Plücker ray embedding
[+ a 7x7 conv of the RGB with ``rgb_skip``] -> concat [pseudo-depth / 20, confidence] (with depth init) ->
multi-view U-Net whose attention runs, per level, over the tokens of all V views jointly or of each view
alone (``attn_scopes``), with PVT-style spatial reduction of keys/values -> head
GroupNorm-GELU-1x1 conv -> offset(3), opacity(1), scale(3), rotation(4), rgb(3)[, depth(1)].

One Gaussian per pixel (537,600 at 6 x 224 x 400), flattened in (view, row, column) order. Centres are
``mu = o + d r + delta`` with rays from :func:`focusgs_warp.geometry.pixel_rays` (camera-z depth d;
docs/conventions.md).

Activations: opacity sigmoid; scale ``exp(x) * scale_base`` (scale_base 0.01 m, no clamp of the
pre-exp value); quaternion (w, x, y, z) L2-normalised; rgb sigmoid; offset raw, in metres.

Depth d (the per-pixel depth handed to ambiguity localization):
- ``use_depth_init`` (paper row (b), Omni-Scene): d = pseudo-depth (holes filled, ``fill_depth_holes``; with
  ``depth_align`` each view's scale first corrected to agree with its overlapping neighbours); with
  ``depth_residual`` the head adds a bounded multiplicative correction
  ``d = pseudo * exp(depth_residual_max * tanh(x))`` (positive, within +-22 % for the default 0.2).
- without it (row (a)): ``d = depth_near + depth_scale * softplus(x)``: positive, beyond ``depth_near``,
  unbounded above, and ~14 m at x = 0 with the defaults (a typical street depth, so training starts sane).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from focusgs_warp import paper
from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.config import check_fields
from focusgs_warp.geometry import pixel_rays, plucker_rays
from focusgs_warp.model.depth_align import align_depth_scales
from focusgs_warp.model.depth_fill import fill_depth_holes
from focusgs_warp.model.gaussians import Gaussians


class AttnScope(str, Enum):
    """Which keys a U-Net level's attention queries see (``PixelBranchConfig.attn_scopes``)."""

    JOINT = "joint"  # the tokens of all V views, one sequence
    VIEW = "view"  # its own view's tokens only (Omni-Scene as released; V times less work)


HEAD_CHANNELS = {"offset": 3, "opacity": 1, "scale": 3, "rotation": 4, "rgb": 3}
"""Per-pixel head outputs in channel order (a depth channel follows when depth is predicted)."""


def compile_backends() -> list[str]:
    """The ``torch.compile`` backends ``PixelBranchConfig.compile`` accepts (dynamo's list, with its debugging ones)."""
    import torch._dynamo

    return sorted(set(torch._dynamo.list_backends()) | {"eager", "aot_eager"})


@dataclass(frozen=True)
class PixelBranchConfig:
    """Configuration of :class:`PixelBranch` (validated on construction; lists become tuples)."""

    in_channels: int = 128
    """Channels of the stride-4 backbone level (the FPN width)."""
    channels: int = 128
    """Width C after the upsampling conv; also the camera and ray embedding width."""
    num_views: int = paper.NUM_VIEWS
    """Rows of the per-camera embedding table (camera ids must be < num_views)."""
    use_depth_init: bool = True
    """Concatenate pseudo-depth/confidence and place Gaussians at the pseudo-depth (row (b)); False is
    the plain baseline (row (a)) that predicts depth."""
    depth_residual: bool = False
    """With depth init, predict a bounded multiplicative correction of the pseudo-depth (off = Omni-Scene)."""
    depth_residual_max: float = 0.2
    """Largest |log(d / pseudo_depth)| of that correction."""
    fill_depth_holes: bool = True
    """With depth init, fill pseudo-depth holes (value 0, no measurement) from their neighbourhood before the
    depth places Gaussians and feeds the ambiguity mask (focusgs_warp.model.depth_fill); the confidence
    channel stays 0 there. False uses the holes as they are (their Gaussians sit on the camera centre)."""
    depth_align: bool = False
    """With depth init, correct each view's pseudo-depth scale so the views agree where they overlap, before
    anything reads it (:func:`focusgs_warp.model.depth_align.align_depth_scales`; not in the paper's protocol)."""
    depth_input_scale: float = 20.0
    """Pseudo-depth is divided by this before concatenation (Omni-Scene: 20 m)."""
    depth_near: float = 0.5
    """Without depth init: smallest predicted depth [m]."""
    depth_scale: float = 20.0
    """Without depth init: d = depth_near + depth_scale * softplus(x) [m]."""
    scale_base: float = 0.01
    """Gaussian scale = exp(x) * scale_base [m] (Omni-Scene: 0.01)."""
    unet_channels: tuple[int, ...] = (128, 256, 512, 512)
    """U-Net widths per level; level 0 is full resolution, each next level halves H and W."""
    attn_sr_ratios: tuple[int, ...] = (8, 8, 4, 2)
    """Per level: PVT key/value spatial-reduction ratio of the cross-view attention (1 = none, 0 = no
    attention at that level). The mid block uses the last level's ratio. Omni-Scene: (8, 8, 4, 2)."""
    attn_scopes: tuple[AttnScope, ...] | None = None
    """Per level: which keys a query attends to, "joint" (the tokens of all V views, one sequence) or "view"
    (its own view's tokens only: Omni-Scene as released, whose processor splits the concatenated sequence
    back per view; V times less work). None = "joint" at every level. The mid block uses the last level's."""
    num_heads: int = 8
    """Attention heads (each attended level's width must be divisible by it)."""
    norm_groups: int = 32
    """GroupNorm groups (every U-Net width must be divisible by it)."""
    rgb_skip: bool = False
    """pixelSplat's high-resolution skip: a 7x7 conv of the input RGB added to the embedding before the U-Net,
    so the per-pixel head sees the image at full resolution, not only through stride-4 features."""
    grad_checkpointing: bool = False
    """Recompute U-Net levels in backward (saves memory at 224 x 400 on GPU; training mode only)."""
    compile: str = ""
    """``torch.compile`` backend for the U-Net: "" runs it eagerly; "inductor" is torch.compile's default (the paper
    preset's U-Net forward 2.0x faster in bf16 on an H100, forward + backward 1.47x, 2026-12-21; the first call
    compiles, 36 s there; inductor on CPU needs a C++ compiler); any name of ``torch._dynamo.list_backends()`` or
    "eager" / "aot_eager" (dynamo's debugging backends). ``nn.Module.compile`` keeps the parameter names, so
    checkpoints load with or without it."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.attn_scopes is not None and len(self.attn_scopes) != len(self.unet_channels):
            raise ValueError(f"attn_scopes: expected None or {len(self.unet_channels)} entries (one per "
                             f"unet_channels level), got {len(self.attn_scopes)}")
        for name in ("in_channels", "channels", "num_views", "num_heads", "norm_groups"):
            check_positive_int(name, getattr(self, name))
        for name in ("depth_residual_max", "depth_input_scale", "depth_near", "depth_scale", "scale_base"):
            check_finite_float(name, getattr(self, name), minimum=0.0, strict=True)
        if not self.unet_channels:
            raise ValueError("unet_channels: expected at least one level")
        for w in self.unet_channels:
            check_positive_int("unet_channels", w)
            if w % self.norm_groups:
                raise ValueError(f"unet_channels: width {w} is not divisible by norm_groups={self.norm_groups}")
        if len(self.attn_sr_ratios) != len(self.unet_channels):
            raise ValueError(
                f"attn_sr_ratios: expected {len(self.unet_channels)} entries (one per unet_channels level), "
                f"got {len(self.attn_sr_ratios)}"
            )
        for w, sr in zip(self.unet_channels, self.attn_sr_ratios):
            if sr < 0:
                raise ValueError(f"attn_sr_ratios: expected ints >= 0, got {sr!r}")
            if sr and w % self.num_heads:
                raise ValueError(f"num_heads: {self.num_heads} does not divide attended width {w}")
        if self.depth_align and not self.use_depth_init:
            raise ValueError("depth_align: needs use_depth_init=True (it aligns the pseudo-depth)")
        if self.depth_residual and not self.use_depth_init:
            raise ValueError("depth_residual: needs use_depth_init=True (the residual corrects the pseudo-depth)")
        if self.compile:
            known = compile_backends()
            if self.compile not in known:
                raise ValueError(f"compile: expected \"\" (eager) or one of {known}, got {self.compile!r}")

    def scope(self, level: int) -> AttnScope:
        """The attention scope of U-Net level ``level`` (-1 = the mid block, which uses the last level's)."""
        return AttnScope.JOINT if self.attn_scopes is None else self.attn_scopes[level]

    @property
    def predicts_depth(self) -> bool:
        """Whether the head has a depth channel."""
        return (not self.use_depth_init) or self.depth_residual


class ResBlock(nn.Module):
    """GroupNorm-SiLU-Conv3x3 twice plus a (1x1 when widths differ) skip, [V, C_in, h, w] -> [V, C_out, h, w]."""

    def __init__(self, c_in: int, c_out: int, groups: int) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(groups if c_in % groups == 0 else 1, c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class CrossViewAttention(nn.Module):
    """Transformer block over the tokens of the V views, [V, C, h, w] -> [V, C, h, w].

    Queries are every pixel of every view; keys/values are the same tokens after a stride-``sr`` conv
    (PVT spatial reduction; inputs zero-padded to a multiple of ``sr``). ``scope="joint"``: one sequence of
    all views, attention matrix (V h w) x (V h w / sr^2); ``scope="view"``: V sequences, each view's queries
    against its own keys, V x (h w) x (h w / sr^2). Pre-norm: x + Attn(LN x), then x + FFN(LN x) (4x GELU MLP).
    """

    def __init__(self, channels: int, heads: int, sr: int, scope: AttnScope = AttnScope.JOINT) -> None:
        super().__init__()
        try:
            scope = AttnScope(scope)
        except ValueError:
            raise ValueError(f"scope: expected one of {[s.value for s in AttnScope]}, got {scope!r}") from None
        self.heads, self.sr, self.scope = heads, sr, scope
        self.norm1 = nn.LayerNorm(channels)
        self.q = nn.Linear(channels, channels)
        self.kv = nn.Linear(channels, 2 * channels)
        self.proj = nn.Linear(channels, channels)
        if sr > 1:
            self.sr_conv = nn.Conv2d(channels, channels, sr, stride=sr)
            self.sr_norm = nn.LayerNorm(channels)
        self.norm2 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, 4 * channels), nn.GELU(), nn.Linear(4 * channels, channels))

    def _reduce(self, y: torch.Tensor, v: int, h: int, w: int) -> torch.Tensor:
        img = y.reshape(v, h, w, -1).permute(0, 3, 1, 2)
        img = F.pad(img, (0, (-w) % self.sr, 0, (-h) % self.sr))
        img = self.sr_conv(img)
        return self.sr_norm(img.flatten(2).transpose(1, 2).reshape(y.shape[0], -1, img.shape[1]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v, c, h, w = x.shape
        seqs = 1 if self.scope is AttnScope.JOINT else v  # joint: one sequence of the V views concatenated
        t = x.permute(0, 2, 3, 1).reshape(seqs, -1, c)
        y = self.norm1(t)
        kv_src = self._reduce(y, v, h, w) if self.sr > 1 else y
        k, val = self.kv(kv_src).chunk(2, dim=-1)
        split = lambda z: z.reshape(seqs, -1, self.heads, c // self.heads).transpose(1, 2)  # noqa: E731
        out = F.scaled_dot_product_attention(split(self.q(y)), split(k), split(val))
        t = t + self.proj(out.transpose(1, 2).reshape(seqs, -1, c))
        t = t + self.ffn(self.norm2(t))
        return t.reshape(v, h, w, c).permute(0, 3, 1, 2)


def _level(c_in: int, c_out: int, sr: int, heads: int, groups: int, scope: AttnScope) -> nn.Sequential:
    block = [ResBlock(c_in, c_out, groups)]
    if sr > 0:
        block.append(CrossViewAttention(c_out, heads, sr, scope))
    return nn.Sequential(*block)


class MultiViewUNet(nn.Module):
    """U-Net with cross-view attention, [V, C_in, H, W] -> [V, unet_channels[0], H, W] (any H, W)."""

    def __init__(self, c_in: int, config: PixelBranchConfig) -> None:
        super().__init__()
        widths, srs = config.unet_channels, config.attn_sr_ratios
        heads, groups = config.num_heads, config.norm_groups
        self.checkpointing = config.grad_checkpointing
        self.stem = nn.Conv2d(c_in, widths[0], 3, padding=1)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        prev = widths[0]
        for i, w in enumerate(widths):
            self.down.append(_level(prev, w, srs[i], heads, groups, config.scope(i)))
            if i < len(widths) - 1:
                self.downsample.append(nn.Conv2d(w, w, 3, stride=2, padding=1))
            prev = w
        mid = [ResBlock(prev, prev, groups)]
        if srs[-1] > 0:
            mid.append(CrossViewAttention(prev, heads, srs[-1], config.scope(-1)))
        mid.append(ResBlock(prev, prev, groups))
        self.mid = nn.Sequential(*mid)
        self.up = nn.ModuleList()
        for i in reversed(range(len(widths))):
            self.up.append(_level(prev + widths[i], widths[i], srs[i], heads, groups, config.scope(i)))
            prev = widths[i]

    def _run(self, module: nn.Module, x: torch.Tensor) -> torch.Tensor:
        if self.checkpointing and self.training and x.requires_grad:
            return checkpoint(module, x, use_reentrant=False)
        return module(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        skips = []
        for i, level in enumerate(self.down):
            x = self._run(level, x)
            skips.append(x)
            if i < len(self.downsample):
                x = self.downsample[i](x)
        x = self._run(self.mid, x)
        for level, skip in zip(self.up, reversed(skips)):
            if x.shape[-2:] != skip.shape[-2:]:
                x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
            x = self._run(level, torch.cat([x, skip], dim=1))
        return x


@dataclass
class PixelBranchOutput:
    """Result of :class:`PixelBranch` for one sample of V views.

    Attributes:
        gaussians: G_base, N = V * H * W, flattened in (view, row, column) order.
        depth: per-pixel camera-z depth d [m] used for the centres, [V, H, W] (ambiguity localization input).
        features: U-Net output per pixel, [V, unet_channels[0], H, W] (for the completion module).
        offsets: centre offsets delta [m], world frame, [V, H, W, 3].
        pseudo_depth: the pseudo depth as the branch read it, [V, H, W] (m, holes 0: before hole filling;
            scale-corrected with ``depth_align``), or None without depth init.
    """

    gaussians: Gaussians
    depth: torch.Tensor
    features: torch.Tensor
    offsets: torch.Tensor
    pseudo_depth: torch.Tensor | None = None


class PixelBranch(nn.Module):
    """Stride-4 features of V views -> pixel-aligned Gaussians (see the module docstring)."""

    def __init__(self, config: PixelBranchConfig) -> None:
        super().__init__()
        if not isinstance(config, PixelBranchConfig):
            raise TypeError(f"config: expected a PixelBranchConfig, got {type(config).__name__}")
        self.config = config
        c = config.channels
        self.feat_conv = nn.Conv2d(config.in_channels, c, 3, padding=1)
        self.camera_embed = nn.Embedding(config.num_views, c)
        nn.init.normal_(self.camera_embed.weight, std=0.02)
        self.ray_embed = nn.Linear(6, c)
        self.rgb_conv = nn.Conv2d(3, c, 7, padding=3) if config.rgb_skip else None
        self.unet = MultiViewUNet(c + (2 if config.use_depth_init else 0), config)
        if config.compile:
            self.unet.compile(backend=config.compile)  # in place: the state dict keeps its names
        w0 = config.unet_channels[0]
        out = sum(HEAD_CHANNELS.values()) + (1 if config.predicts_depth else 0)
        self.head = nn.Sequential(nn.GroupNorm(config.norm_groups, w0), nn.GELU(), nn.Conv2d(w0, out, 1))

    @staticmethod
    def gaussian_count(num_views: int, height: int, width: int) -> int:
        """Number of Gaussians the branch emits: one per input pixel."""
        return num_views * height * width

    def _check_inputs(self, features, Ks, viewmats, height, width, pseudo_depth, pseudo_conf, camera_ids, images):
        for name, value in (("height", height), ("width", width)):
            check_positive_int(name, value)
        dims: dict[str, int] = {}
        check_tensor("features", features, ("V", self.config.in_channels, "h", "w"), dims=dims)
        check_tensor("Ks", Ks, ("V", 3, 3), dims=dims)
        check_tensor("viewmats", viewmats, ("V", 4, 4), dims=dims)
        if self.config.use_depth_init:
            if pseudo_depth is None:
                raise ValueError("pseudo_depth: required when config.use_depth_init is True, got None")
            check_tensor("pseudo_depth", pseudo_depth, ("V", height, width), dims=dims, finite=True)
            if pseudo_conf is not None:
                check_tensor("pseudo_conf", pseudo_conf, ("V", height, width), dims=dims)
        if self.config.rgb_skip:
            if images is None:
                raise ValueError("images: required when config.rgb_skip is True, got None")
            check_tensor("images", images, ("V", height, width, 3), dims=dims)
        if camera_ids is not None:
            check_tensor("camera_ids", camera_ids, ("V",), dims=dims, dtype=(torch.int64, torch.int32))
            if camera_ids.numel() and (int(camera_ids.min()) < 0 or int(camera_ids.max()) >= self.config.num_views):
                raise ValueError(f"camera_ids: expected values in [0, {self.config.num_views}), got {camera_ids.tolist()}")
        elif dims["V"] > self.config.num_views:
            raise ValueError(f"features: {dims['V']} views exceed config.num_views={self.config.num_views}")

    def _embed(self, features, Ks, viewmats, height, width, pseudo_depth, pseudo_conf, camera_ids, images):
        v = features.shape[0]
        x = F.interpolate(self.feat_conv(features), size=(height, width), mode="bilinear", align_corners=False)
        x = F.gelu(x)
        # Rays stay in the cameras' dtype (float32/64) even under autocast (geometry.full_precision): bf16 rays
        # would move centres by decimetres at street depths.
        origins, dirs = pixel_rays(Ks, viewmats, height, width)
        if camera_ids is None:
            camera_ids = torch.arange(v, device=features.device)
        # every term in x's dtype: an fp32 embedding table added to the bf16 features under autocast would promote
        # the full-resolution embedding to fp32 (twice the bytes, and a cast back at the U-Net's stem)
        x = x + self.camera_embed(camera_ids.long()).to(x.dtype)[:, :, None, None]
        x = x + self.ray_embed(plucker_rays(origins, dirs).to(self.ray_embed.weight.dtype)).permute(0, 3, 1, 2).to(x.dtype)
        if self.rgb_conv is not None:
            x = x + self.rgb_conv(images.permute(0, 3, 1, 2).to(self.rgb_conv.weight.dtype)).to(x.dtype)
        if self.config.use_depth_init:
            conf = torch.ones_like(pseudo_depth) if pseudo_conf is None else pseudo_conf
            depth_in = torch.stack([pseudo_depth / self.config.depth_input_scale, conf], dim=1)
            x = torch.cat([x, depth_in.to(x.dtype)], dim=1)
        return x, origins, dirs

    def _depth(self, raw: torch.Tensor | None, pseudo_depth: torch.Tensor | None) -> torch.Tensor:
        cfg = self.config
        if cfg.use_depth_init:
            d = pseudo_depth if raw is None else pseudo_depth.to(raw.dtype)
            if cfg.depth_residual:
                d = d * torch.exp(cfg.depth_residual_max * torch.tanh(raw))
            return d
        return cfg.depth_near + cfg.depth_scale * F.softplus(raw)

    def forward(
        self,
        features: torch.Tensor,
        *,
        Ks: torch.Tensor,
        viewmats: torch.Tensor,
        height: int,
        width: int,
        pseudo_depth: torch.Tensor | None = None,
        pseudo_conf: torch.Tensor | None = None,
        camera_ids: torch.Tensor | None = None,
        images: torch.Tensor | None = None,
    ) -> PixelBranchOutput:
        """Predict G_base for one sample.

        Args:
            features: stride-4 backbone level, [V, in_channels, h, w].
            Ks, viewmats: intrinsics in pixels [V, 3, 3] and world-to-camera matrices [V, 4, 4] of the
                input views at ``height`` x ``width``.
            pseudo_depth: metric pseudo-depth [m], [V, H, W]; required with ``use_depth_init``, ignored without.
            pseudo_conf: its confidence in [0, 1], [V, H, W]; None means all ones.
            camera_ids: camera embedding row per view, [V] int; None means 0..V-1.
            images: the input RGB in [0, 1], [V, H, W, 3]; required with ``rgb_skip``.
        """
        self._check_inputs(features, Ks, viewmats, height, width, pseudo_depth, pseudo_conf, camera_ids, images)
        if self.config.use_depth_init and self.config.depth_align:
            pseudo_depth = align_depth_scales(pseudo_depth, Ks, viewmats)[0]
        read = pseudo_depth if self.config.use_depth_init else None
        if self.config.use_depth_init and self.config.fill_depth_holes:
            pseudo_depth = fill_depth_holes(pseudo_depth)
        x, origins, dirs = self._embed(features, Ks, viewmats, height, width, pseudo_depth, pseudo_conf, camera_ids,
                                       images)
        feats = self.unet(x)
        raw = self.head(feats).permute(0, 2, 3, 1)  # [V, H, W, 14 (+1)]
        with torch.autocast(device_type=raw.device.type, enabled=False):  # Gaussians in full precision
            out = self._decode(raw.to(origins.dtype), origins, dirs, pseudo_depth, feats)
        return replace(out, pseudo_depth=read)

    def _decode(self, raw, origins, dirs, pseudo_depth, feats) -> PixelBranchOutput:
        parts = torch.split(raw, list(HEAD_CHANNELS.values()) + [raw.shape[-1] - 14], dim=-1)
        offset, opacity, scale, rotation, rgb, depth_raw = parts
        depth = self._depth(depth_raw[..., 0] if self.config.predicts_depth else None, pseudo_depth)
        means = origins + depth[..., None] * dirs + offset
        gaussians = Gaussians(
            means=means.reshape(-1, 3),
            quats=F.normalize(rotation, dim=-1).reshape(-1, 4),
            scales=(torch.exp(scale) * self.config.scale_base).reshape(-1, 3),
            opacities=torch.sigmoid(opacity).reshape(-1),
            colors=torch.sigmoid(rgb).reshape(-1, 3),
        )
        return PixelBranchOutput(gaussians=gaussians, depth=depth, features=feats, offsets=offset)
