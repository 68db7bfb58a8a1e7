"""Query anchors for the completion module: 2D mask (by ``QuerySource``) -> ray segments -> N_q points.

Every mask variant goes through the same lifting and sampling, so the rows differ only in where the
mask comes from. ``random_volume`` (row (c)) skips the mask and draws N_q points uniformly in
``ambiguity.volume_range``. An empty mask falls back to the segments of all pixels with valid depth
(reported in ``Reconstruction.used_fallback``).
"""

from __future__ import annotations

import torch

from focusgs_warp.data.sample import Sample
from focusgs_warp.eval import masks
from focusgs_warp.ops.ambiguity import ambiguity_mask
from focusgs_warp.ops.lifting import lift_segments
from focusgs_warp.ops.sampling import sample_queries


def query_mask(config, recon, sample: Sample, generator) -> torch.Tensor:
    """The 2D mask [V, H, W] the queries are lifted from, for ``config.query_source``."""
    from focusgs_warp.model.focusgs import QuerySource

    amb = config.ambiguity
    source = config.query_source
    depth = recon.depth.detach().float()
    if source in (QuerySource.MANIFOLD, QuerySource.RANDOM_MASK):
        mask = ambiguity_mask(depth, tau_g=amb.tau_g, kernel_size=amb.kernel_size, depth_range=amb.depth_range).mask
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
    if config.query_source is QuerySource.RANDOM_VOLUME:
        # queries ignore the manifold; the masked losses still use it (only the placement differs)
        recon.mask = ambiguity_mask(recon.depth.detach().float(), tau_g=amb.tau_g, kernel_size=amb.kernel_size,
                                    depth_range=amb.depth_range).mask
        box = torch.tensor(amb.volume_range, dtype=torch.float32)
        u = torch.rand(n_q, 3, generator=generator)
        return (box[:3] + u * (box[3:] - box[:3])).to(device, recon.base.means.dtype)
    views = sample.inputs
    depth = recon.depth.detach().float()
    mask = query_mask(config, recon, sample, generator)
    kw = dict(kappa_rel=amb.kappa_rel, kappa_abs=amb.kappa_abs)
    segments = lift_segments(depth, mask, views.Ks.float(), views.viewmats.float(), **kw)
    everywhere = lambda: lift_segments(depth, torch.ones_like(mask), views.Ks.float(),  # noqa: E731
                                       views.viewmats.float(), **kw)
    samples = sample_queries(segments, n_q, generator=generator, fallback=everywhere)
    recon.mask = mask
    recon.n_segments = 0 if samples.used_fallback else segments.count
    recon.used_fallback = samples.used_fallback
    return samples.positions.to(recon.base.means.dtype)
