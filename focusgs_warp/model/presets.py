"""Named configs for every row of the paper's tables, at paper scale and at CPU scale.

``preset(row, scale="paper" | "cpu")`` returns a :class:`FocusGSConfig`; ``configs/*.yaml`` mirror these.

Rows: ``pixel_baseline`` (a), ``depth_init`` (b), ``random_completion`` (c), ``focusgs`` (d),
``mask_random``, ``mask_rgb_edge``, ``mask_learned``, ``mask_oracle``, ``no_self_context``, ``no_cross_view``,
``omni_like``. The paper setting is 224x400, ResNet-50 + FPN 128, N_q = 60,000, 4 blocks; the CPU
setting is 112x200 or smaller, ResNet-18 + FPN 64, a light U-Net, 64-channel completion and
N_q = 60,000 * (112*200)/(224*400) = 15,000 (the same queries per pixel). The ``tiny`` setting (the
demo checkpoint, 56x100) uses a 0.3 M-parameter CNN trunk + FPN 32 and N_q = 3,750. The ``gpu`` setting
(112x200, one H100 call per row) uses ResNet-18 + FPN 64, a (64, 128, 192) U-Net with attention at every
level and N_q = 15,000.
"""

from __future__ import annotations

import dataclasses

from focusgs_warp.model.backbone import BackboneConfig
from focusgs_warp.model.completion import CompletionConfig
from focusgs_warp.model.deformable_attention import MultiViewDeformableAttentionConfig
from focusgs_warp.model.focusgs import FocusGSConfig
from focusgs_warp.model.pixel_branch import PixelBranchConfig
from focusgs_warp.model.query_sources import AmbiguityConfig, QuerySource
from focusgs_warp.model.volume_branch import VolumeBranchConfig

ROWS = ("pixel_baseline", "depth_init", "random_completion", "focusgs", "mask_random", "mask_rgb_edge",
        "mask_learned", "mask_oracle", "no_self_context", "no_cross_view", "omni_like")
PAPER_PIXELS = 224 * 400
ROW_SOURCES = {"random_completion": QuerySource.RANDOM_VOLUME, "mask_random": QuerySource.RANDOM_MASK,
               "mask_rgb_edge": QuerySource.RGB_EDGE, "mask_oracle": QuerySource.ORACLE,
               "mask_learned": QuerySource.LEARNED}
"""The query source of each row that does not use the manifold (the others: ``QuerySource.MANIFOLD``)."""


def scaled_queries(n_queries: int, height: int, width: int) -> int:
    """N_q scaled to a resolution so the queries per input pixel stay those of the paper at 224x400."""
    return max(1, round(n_queries * height * width / PAPER_PIXELS))


def _base(scale: str, n_queries: int | None) -> FocusGSConfig:
    cfg = _trunk(scale, n_queries)
    # Every depth-init row predicts a bounded residual on the pseudo depth, so the base's own depth (not the
    # raw pseudo depth) places G_base and feeds the ambiguity mask, as the paper computes O_d on the
    # predicted depth.
    return dataclasses.replace(cfg, pixel=dataclasses.replace(cfg.pixel, depth_residual=True))


def _trunk(scale: str, n_queries: int | None) -> FocusGSConfig:
    if scale == "paper":
        return FocusGSConfig(backbone=BackboneConfig.paper(), pixel=PixelBranchConfig.paper(),
                             completion=CompletionConfig(n_queries=n_queries or 60_000))
    if scale == "tiny":
        c = 32
        attention = MultiViewDeformableAttentionConfig(embed_dims=c, num_groups=4, num_learnable=2)
        pixel = PixelBranchConfig(in_channels=c, channels=32, unet_channels=(32, 48, 64), attn_sr_ratios=(0, 4, 2),
                                  num_heads=2, norm_groups=8)
        return FocusGSConfig(
            backbone=BackboneConfig.tiny(), pixel=pixel,
            completion=CompletionConfig(n_queries=n_queries or scaled_queries(60_000, 56, 100), embed_dims=c,
                                        n_blocks=4, attention=attention, voxel_size=0.5),
        )
    if scale == "gpu":
        # One H100 call trains a row (issue "A trained FocusGS"): 112x200, ResNet-18 + FPN 64 (random init,
        # trainable BN), a U-Net with attention at every level (per view at full resolution), bf16 in training.
        c = 64
        attention = MultiViewDeformableAttentionConfig(embed_dims=c, num_groups=4, num_learnable=2)
        pixel = PixelBranchConfig(in_channels=c, channels=c, unet_channels=(64, 128, 192), attn_sr_ratios=(4, 4, 2),
                                  attn_scopes=("view", "joint", "joint"), num_heads=4, norm_groups=16)
        return FocusGSConfig(
            backbone=BackboneConfig(name="resnet18", fpn_channels=c, frozen_bn=False), pixel=pixel,
            completion=CompletionConfig(n_queries=n_queries or scaled_queries(60_000, 112, 200), embed_dims=c,
                                        n_blocks=4, attention=attention, voxel_size=0.5),
        )
    if scale == "cpu":
        c = 64
        attention = MultiViewDeformableAttentionConfig(embed_dims=c, num_groups=4, num_learnable=2)
        return FocusGSConfig(
            backbone=BackboneConfig.light(), pixel=PixelBranchConfig.light(in_channels=c),
            completion=CompletionConfig(n_queries=n_queries or scaled_queries(60_000, 112, 200), embed_dims=c,
                                        n_blocks=4, attention=attention, voxel_size=0.5),
        )
    raise ValueError(f"scale: expected 'paper', 'gpu', 'cpu' or 'tiny', got {scale!r}")


def _volume(scale: str) -> VolumeBranchConfig:
    if scale == "paper":
        return VolumeBranchConfig()
    # Smaller scales keep the paper's ratio of Gaussians, FocusGS / Omni-like = 597,600 / 2,307,072 = 0.26:
    # the same 100 x 100 x 15 m range with fewer x/y cells (cpu 96x96x16, tiny 48x48x16).
    if scale == "tiny":
        return VolumeBranchConfig(grid=(48, 48, 16), channels=32, num_heads=2, ffn_dims=64, pixel_feature_channels=32,
                                  pos_dims=(12, 12, 8))
    return VolumeBranchConfig(grid=(96, 96, 16), channels=64, num_heads=4, ffn_dims=128,
                              pixel_feature_channels=64 if scale == "gpu" else 32, pos_dims=(24, 24, 16))


def preset(row: str, *, scale: str = "paper", n_queries: int | None = None, n_blocks: int | None = None) -> FocusGSConfig:
    """The config of one table row (see the module docstring)."""
    if row not in ROWS:
        raise ValueError(f"row: expected one of {', '.join(ROWS)}, got {row!r}")
    cfg = _base(scale, n_queries)
    comp = cfg.completion
    if n_blocks is not None:
        comp = dataclasses.replace(comp, n_blocks=n_blocks)
    replace = dataclasses.replace
    if row == "pixel_baseline":
        return replace(cfg, pixel=replace(cfg.pixel, use_depth_init=False, depth_residual=False), completion=None)
    if row == "depth_init":
        return replace(cfg, completion=None)
    if row == "omni_like":
        return replace(cfg, completion=None, volume=_volume(scale))
    if row == "no_self_context":
        comp = replace(comp, use_self_context=False)
    if row == "no_cross_view":
        comp = replace(comp, use_cross_view=False)
    return replace(cfg, completion=comp, query_source=ROW_SOURCES.get(row, QuerySource.MANIFOLD),
                   ambiguity=AmbiguityConfig())
