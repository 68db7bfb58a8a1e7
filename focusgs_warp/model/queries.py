"""Query anchors for the completion module: 2D mask (by ``QuerySource``) -> ray segments -> N_q points.

Every mask variant goes through the same lifting and sampling, so the rows differ only in where the
mask comes from. ``random_volume`` (row (c)) skips the mask and draws N_q points uniformly in
``ambiguity.volume_range``. An empty mask falls back to the segments of all pixels with valid depth
(reported in ``Reconstruction.used_fallback``).

Localization depth: the base's predicted depth, detached, clipped to ``ambiguity.depth_range`` (the
paper's [0, 100] m). With ``ambiguity.lift_clipped`` (default) the clipped depth is also what is lifted,
and pixels at or beyond the clip (sky, pseudo-depth holes at 0) are left out of every mask before lifting,
so no query lands beyond the far clip and the sky does not take the budget. The threshold is
``ambiguity.threshold(W)`` (tau_g scaled with the pixel footprint).
"""

from __future__ import annotations

import torch

from focusgs_warp.data.sample import Sample
from focusgs_warp.eval import masks
from focusgs_warp.ops.ambiguity import ambiguity_mask
from focusgs_warp.ops.lifting import lift_segments
from focusgs_warp.ops.sampling import sample_queries


def manifold_mask(depth: torch.Tensor, amb) -> torch.Tensor:
    """O_d [V, H, W] of the depth [V, H, W] with the options of ``amb`` (an AmbiguityConfig)."""
    return ambiguity_mask(depth, tau_g=amb.threshold(depth.shape[-1]), kernel_size=amb.kernel_size,
                          depth_range=amb.depth_range).mask


def liftable(depth: torch.Tensor, amb) -> tuple[torch.Tensor, torch.Tensor]:
    """``(depth to lift [V, H, W], pixels that may be lifted [V, H, W] bool)`` (module docstring)."""
    if not amb.lift_clipped:
        return depth, torch.ones_like(depth, dtype=torch.bool)
    lo, hi = amb.depth_range
    return depth.clamp(lo, hi), (depth > lo) & (depth < hi)


def query_mask(config, recon, sample: Sample, generator) -> torch.Tensor:
    """The 2D mask [V, H, W] the queries are lifted from, for ``config.query_source`` (before the clip rule)."""
    from focusgs_warp.model.focusgs import QuerySource

    amb = config.ambiguity
    source = config.query_source
    depth = recon.depth.detach().float()
    if source in (QuerySource.MANIFOLD, QuerySource.RANDOM_MASK):
        mask = manifold_mask(depth, amb)
        return mask if source is QuerySource.MANIFOLD else masks.random_mask(mask, generator=generator)
    if source is QuerySource.RGB_EDGE:
        return masks.rgb_edge_mask(sample.inputs.images, kernel_size=amb.kernel_size)
    if source is QuerySource.ORACLE:
        return _oracle_mask(recon, sample, amb.oracle_top_fraction)
    if source is QuerySource.LEARNED:
        return recon.mask_logits.detach() > 0  # sigmoid(logit) > 0.5
    raise ValueError(f"query_source: {source.value!r} has no 2D mask")


def oracle_target(recon, sample: Sample, top_fraction: float) -> torch.Tensor:
    """The oracle error mask of G_base at the input views (the learned head's training target)."""
    return _oracle_mask(recon, sample, top_fraction)


def _oracle_mask(recon, sample: Sample, top_fraction: float) -> torch.Tensor:
    """Top-error pixels of G_base rendered at the input views (no gradient)."""
    from focusgs_warp.ops import rasterize

    views = sample.inputs
    b = recon.base.detach()
    with torch.no_grad():
        out = rasterize(b.means, b.quats, b.scales, b.opacities, b.colors, views.viewmats, views.Ks,
                        views.width, views.height, check_finite=False)
    return masks.oracle_error_mask(out.rgb, views.images, top_fraction=top_fraction)


def sample_anchors(config, recon, sample: Sample, generator) -> torch.Tensor:
    """N_q anchors [N_q, 3] (world, m); fills ``recon.mask``, ``n_segments`` and ``used_fallback``."""
    from focusgs_warp.model.focusgs import QuerySource

    n_q = config.completion.n_queries
    device = recon.base.means.device
    amb = config.ambiguity
    raw_depth = recon.depth.detach().float()
    depth, valid = liftable(raw_depth, amb)
    if config.query_source is QuerySource.RANDOM_VOLUME:
        # queries ignore the manifold; the masked losses still use it (only the placement differs)
        recon.mask = manifold_mask(raw_depth, amb) & valid
        box = torch.tensor(amb.volume_range, dtype=torch.float32)
        u = torch.rand(n_q, 3, generator=generator)
        return (box[:3] + u * (box[3:] - box[:3])).to(device, recon.base.means.dtype)
    views = sample.inputs
    mask = query_mask(config, recon, sample, generator) & valid
    kw = dict(kappa_rel=amb.kappa_rel, kappa_abs=amb.kappa_abs)
    segments = lift_segments(depth, mask, views.Ks.float(), views.viewmats.float(), **kw)

    def everywhere():  # evaluated only for an empty mask; an all-sky sample lifts every pixel at the clip
        return lift_segments(depth, valid if bool(valid.any()) else torch.ones_like(valid), views.Ks.float(),
                             views.viewmats.float(), **kw)

    samples = sample_queries(segments, n_q, generator=generator, fallback=everywhere, weighting=amb.query_weighting)
    recon.mask = mask
    recon.n_segments = 0 if samples.used_fallback else segments.count
    recon.used_fallback = samples.used_fallback
    return samples.positions.to(recon.base.means.dtype)
