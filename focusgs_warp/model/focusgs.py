"""FocusGS and its comparison rows as one configurable model.

``FocusGS(config)(sample) -> Reconstruction``: backbone -> pixel-aligned base Gaussians (G_base) ->
[ambiguity localization on the predicted depth -> ray-segment lifting -> N_q queries -> targeted
structure completion (G_comp)] and/or [an Omni-Scene-like triplane volume branch (G_vol)].

Rows of the paper are config switches, not forks (each row's switches in ``configs/row/<row>.yaml``,
composed by :mod:`focusgs_warp.presets`; the query sources in :mod:`focusgs_warp.model.query_sources`):
(a) pixel baseline: ``pixel.use_depth_init=False``, ``completion=None``; (b) + depth init;
(c) + random structure completion: ``query_source="random_volume"``; (d) FocusGS: ``"manifold"``;
mask variants ``random_mask`` / ``rgb_edge`` / ``oracle`` / ``learned`` (a small head on the pixel
features, trained with BCE towards the oracle error mask of the base render); w/o self-context / cross-view through
``completion.use_self_context`` / ``use_cross_view``; Omni-like: ``volume=VolumeBranchConfig()``.
"""

from __future__ import annotations

import contextlib
import zlib
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from focusgs_warp.config import check_fields
from focusgs_warp.data.sample import Sample
from focusgs_warp.model.backbone import Backbone, BackboneConfig
from focusgs_warp.model.completion import CompletionConfig, TargetedCompletion
from focusgs_warp.model.decoder import Render, render
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.pixel_branch import PixelBranch, PixelBranchConfig
from focusgs_warp.model.query_sources import (
    HEAD_SOURCES, AmbiguityConfig, Anchors, QuerySource, mask_head, sample_anchors,
)
from focusgs_warp.model.sky import Sky, SkyConfig, SkyHead
from focusgs_warp.model.volume_branch import VolumeBranch, VolumeBranchConfig


@dataclass(frozen=True)
class FocusGSConfig:
    """The whole model. ``completion=None`` gives the pixel-only rows; ``volume`` adds the Omni-like branch."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    """ResNet + FPN (stride-4 level feeds the pixel branch)."""
    pixel: PixelBranchConfig = field(default_factory=PixelBranchConfig)
    """Pixel-aligned base Gaussians (one per input pixel)."""
    ambiguity: AmbiguityConfig = field(default_factory=AmbiguityConfig)
    """Mask, lifting and sampling options."""
    completion: CompletionConfig | None = field(default_factory=CompletionConfig)
    """Targeted structure completion; None disables it (rows (a), (b), Omni-like)."""
    query_source: QuerySource = QuerySource.MANIFOLD
    """Where completion queries come from (ours, random volume, mask variants)."""
    volume: VolumeBranchConfig | None = None
    """Omni-Scene-like dense volume branch; None disables it."""
    sky: SkyConfig | None = None
    """A predicted sky behind every G_final render (``model.sky``); None renders onto black, as the paper's
    protocol does."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.pixel.in_channels != self.backbone.fpn_channels:
            raise ValueError(f"pixel.in_channels: expected backbone.fpn_channels={self.backbone.fpn_channels}, "
                             f"got {self.pixel.in_channels}")
        if self.completion is not None and self.completion.attention.embed_dims != self.completion.embed_dims:
            raise ValueError("completion.attention.embed_dims: expected completion.embed_dims")
        if self.volume is not None:
            image_channels = self.volume.value_channels or self.volume.channels
            if image_channels != self.backbone.fpn_channels:
                raise ValueError(f"volume.value_channels: the volume branch reads backbone features with "
                                 f"{self.backbone.fpn_channels} channels, got {image_channels}")
        if self.volume is not None and self.volume.pixel_feature_channels not in (None, self.pixel.unet_channels[0]):
            raise ValueError(f"volume.pixel_feature_channels: expected None or pixel.unet_channels[0]="
                             f"{self.pixel.unet_channels[0]}, got {self.volume.pixel_feature_channels}")

    def gaussian_counts(self, num_views: int, height: int, width: int) -> dict[str, int]:
        """Gaussians per sample (base, completion, volume, total), computed without building the model."""
        base = PixelBranch.gaussian_count(num_views, height, width)
        comp = self.completion.n_queries if self.completion is not None else 0
        vol = self.volume.num_gaussians if self.volume is not None else 0
        return {"base": base, "completion": comp, "volume": vol, "total": base + comp + vol}


@dataclass
class Reconstruction:
    """What :class:`FocusGS` produces for one sample.

    Attributes:
        base: G_base (pixel-aligned), N = V H W.
        completion: G_comp (N_q) or None.
        volume: Omni-like volume Gaussians or None.
        depth: predicted per-pixel depth of the input views [m], [V, H, W].
        mask: the 2D mask the queries were lifted from, bool [V, H, W], or None.
        n_segments: number of lifted segments (0 when the fallback was used or no lifting).
        used_fallback: True when the mask was empty and queries came from all pixels' segments.
        anchors: the sampled query anchors [Q, 3] before refinement, or None.
        mask_logits: the learned mask head's logits [V, H, W] (``learned`` source only), or None.
        sky: the predicted sky (``model.sky``), or None (black).
        pseudo_depth: the input views' pseudo depth as the pixel branch read it ([V, H, W], m, holes 0;
            scale-corrected with ``model.pixel.depth_align``), or None without depth init: the masked depth
            term's target.
    """

    base: Gaussians
    completion: Gaussians | None = None
    volume: Gaussians | None = None
    depth: torch.Tensor | None = None
    mask: torch.Tensor | None = None
    n_segments: int = 0
    used_fallback: bool = False
    anchors: torch.Tensor | None = None
    mask_logits: torch.Tensor | None = None
    sky: Sky | None = None
    pseudo_depth: torch.Tensor | None = None

    def render(self, views) -> Render:
        """G_final rendered at ``views`` over the sky (black without one): what every score and image uses."""
        return render(self.gaussians, views, sky=self.sky)

    @property
    def extra(self) -> Gaussians | None:
        """The Gaussians added to G_base (completion or volume), rendered alone for the auxiliary losses."""
        return self.completion if self.completion is not None else self.volume

    @property
    def gaussians(self) -> Gaussians:
        """G_final = G_base U extra (base first)."""
        return self.base if self.extra is None else Gaussians.cat([self.base, self.extra])

    def query_anchors(self) -> Anchors | None:
        """The completion's anchors with their mask, to pass as ``FocusGS.forward(anchors=...)``; None without them."""
        if self.anchors is None:
            return None
        return Anchors(positions=self.anchors, mask=self.mask, n_segments=self.n_segments,
                       used_fallback=self.used_fallback)

    def parts(self) -> dict[str, Gaussians]:
        """Named parts for export (USD prims): Base, and Completion or Volume when present."""
        out = {"Base": self.base}
        if self.completion is not None:
            out["Completion"] = self.completion
        if self.volume is not None:
            out["Volume"] = self.volume
        return out

    def counts(self) -> dict[str, int]:
        n = lambda g: 0 if g is None else g.count  # noqa: E731
        return {"base": self.base.count, "completion": n(self.completion), "volume": n(self.volume),
                "total": self.base.count + n(self.completion) + n(self.volume)}


class FocusGS(nn.Module):
    """FocusGS and the comparison rows (see the module docstring)."""

    def __init__(self, config: FocusGSConfig | None = None, *, restore: bool = False) -> None:
        """``restore=True`` when a checkpoint's state dict will be loaded next (the backbone reads no weights file)."""
        super().__init__()
        self.config = config = config or FocusGSConfig()
        self.backbone = Backbone(config.backbone, restore=restore)
        self.pixel = PixelBranch(config.pixel)
        self.completion = TargetedCompletion(config.completion) if config.completion is not None else None
        self.volume = VolumeBranch(config.volume) if config.volume is not None else None
        self.mask_head = None
        if config.completion is not None and config.query_source in HEAD_SOURCES:
            self.mask_head = mask_head(config.pixel.unet_channels[0])
        self.sky = SkyHead(config.backbone.fpn_channels, config.sky) if config.sky is not None else None
        self.pixel_level = None  # completion.pixel_level: pixel features -> the backbone levels' channels
        if config.completion is not None and config.completion.pixel_level:
            self.pixel_level = nn.Conv2d(config.pixel.unet_channels[0], config.backbone.fpn_channels, 1)

    def forward(self, sample: Sample, *, generator: torch.Generator | None = None, stage=None,
                anchors: Anchors | None = None) -> Reconstruction:
        """Reconstruct one sample from its input views.

        ``generator`` (a CPU torch.Generator) makes query sampling reproducible; by default it is
        seeded from the sample key in eval mode and torch's global RNG is used in training.
        ``anchors``: completion queries to use instead of sampling them, e.g. another reconstruction's
        ``recon.query_anchors()``, to compare two precisions or two checkpoints on the same queries (the draw
        of N_q points from the mask is discontinuous: one pixel more in the mask moves many of them).
        ``stage``: an optional ``stage(name) -> context manager`` wrapped around each part ("backbone",
        "pixel", "queries", "completion", "volume"), e.g. the per-stage timer of ``focusgs bench model``.
        """
        stage = stage or contextlib.nullcontext  # nullcontext(name): a no-op stage
        if anchors is not None and not isinstance(anchors, Anchors):
            raise TypeError(f"anchors: expected Anchors (Reconstruction.query_anchors()) or None, "
                            f"got {type(anchors).__name__}")
        if anchors is not None and self.completion is None:
            raise ValueError("anchors: this model has no completion branch to take them, expected None")
        views = sample.inputs
        H, W = views.height, views.width
        with stage("backbone"):
            levels = self.backbone(views.images)
            sky = self.sky(levels[-1]) if self.sky is not None else None
        with stage("pixel"):
            pix = self.pixel(levels[0], Ks=views.Ks, viewmats=views.viewmats, height=H, width=W,
                             pseudo_depth=sample.pseudo_depth, pseudo_conf=sample.pseudo_conf, images=views.images)
            recon = Reconstruction(base=pix.gaussians, depth=pix.depth, sky=sky, pseudo_depth=pix.pseudo_depth)
            if self.mask_head is not None:
                recon.mask_logits = self.mask_head(pix.features)[:, 0]
        if self.completion is not None:
            if generator is None and not self.training:
                generator = torch.Generator().manual_seed(zlib.crc32(sample.key.encode()))
            if anchors is None:
                with stage("queries"):
                    anchors = sample_anchors(self.config, recon, sample, generator)
            else:
                means = recon.base.means
                anchors = replace(anchors, positions=anchors.positions.to(means), mask=anchors.mask.to(means.device))
            with stage("completion"):
                n_levels = self.config.completion.attention.num_levels
                maps = list(levels[:n_levels])
                if self.pixel_level is not None:  # full resolution first, then the backbone's coarser levels
                    maps = [self.pixel_level(pix.features)] + maps[:n_levels - 1]
                out = self.completion(anchors.positions, maps, views.Ks, views.viewmats, image_size=(H, W))
            recon.completion = out.gaussians
            recon.anchors = anchors.positions
            recon.mask, recon.n_segments, recon.used_fallback = anchors.mask, anchors.n_segments, anchors.used_fallback
        if self.volume is not None:
            with stage("volume"):
                n_levels = self.config.volume.num_levels
                fuse = self.config.volume.pixel_feature_channels is not None
                feats = pix.features.permute(0, 2, 3, 1).reshape(-1, pix.features.shape[1]) if fuse else None
                vol = self.volume(levels[:n_levels], views.Ks, views.viewmats, image_size=(H, W),
                                  pixel_means=pix.gaussians.means if fuse else None, pixel_features=feats)
            recon.volume = vol.gaussians
        return recon


__all__ = ["FocusGS", "FocusGSConfig", "Reconstruction"]
