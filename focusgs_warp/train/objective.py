"""One training step's loss: reconstruct a sample, render it, apply the FocusGS objective.

- G_final = G_base U extra is rendered at every target view (18 for driving samples) and compared with
  the target images (full L1 + LPIPS).
- The extra Gaussians alone (G_comp, or the Omni-like volume Gaussians) are rendered at the *input*
  views, where the 2D mask is defined, for the masked terms: masked L1, masked LPIPS and masked depth
  against the pseudo metric depth, weighted by its confidence (GT depth is never used for training).
- The mask is the one the queries were lifted from (the ambiguity manifold for FocusGS, the variant's
  mask for the mask rows, the manifold for random-volume queries); for the Omni-like row it is
  Omni-Scene's: input pixels whose pseudo-depth point lies inside the volume range.
- The ``learned`` mask row adds ``learned_mask_weight * BCE(head logits, oracle error mask of G_base)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from focusgs_warp.data.sample import Sample, Views
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.ops import rasterize


@dataclass
class Render:
    """rgb [V, H, W, 3], accumulated depth and alpha [V, H, W] of one Gaussian set at some views."""

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor


def render(gaussians: Gaussians, views: Views, *, background=None) -> Render:
    """Render ``gaussians`` at ``views`` (all views in one launch)."""
    g = gaussians
    out = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, views.viewmats, views.Ks,
                    views.width, views.height, background=background, check_finite=False)
    return Render(rgb=out.rgb, depth=out.depth, alpha=out.alpha)


def volume_range_mask(sample: Sample, volume_range) -> torch.Tensor:
    """Input pixels whose pseudo-depth point lies inside ``volume_range`` (Omni-Scene's volume-loss mask)."""
    from focusgs_warp.geometry import pixel_rays

    v = sample.inputs
    origins, dirs = pixel_rays(v.Ks, v.viewmats, v.height, v.width)
    pts = origins + sample.pseudo_depth[..., None] * dirs
    lo = torch.tensor(volume_range[:3], dtype=pts.dtype, device=pts.device)
    hi = torch.tensor(volume_range[3:], dtype=pts.dtype, device=pts.device)
    return ((pts >= lo) & (pts <= hi)).all(-1) & (sample.pseudo_depth > 0)


class Objective:
    """``objective(model, sample) -> (loss, scalars)`` for :class:`focusgs_warp.train.trainer.Trainer`."""

    def __init__(self, loss) -> None:
        self.loss = loss

    def __call__(self, model, sample: Sample):
        recon = model(sample)
        terms = self.terms(model, recon, sample)
        scalars = {k: float(v.detach()) for k, v in terms.items()}
        scalars.update({f"count_{k}": float(n) for k, n in recon.counts().items()})
        if recon.mask is not None:
            scalars["mask_fraction"] = float(recon.mask.float().mean())
        return terms["total"], scalars

    def terms(self, model, recon, sample: Sample) -> dict[str, torch.Tensor]:
        full = render(recon.gaussians, sample.targets)
        kwargs = {}
        if recon.extra is not None:
            if sample.pseudo_depth is None:
                raise ValueError("sample.pseudo_depth: the masked depth term needs pseudo depth of the input views")
            extra = render(recon.extra, sample.inputs)
            mask = recon.mask
            if mask is None:
                cfg = getattr(model, "module", model).config
                mask = volume_range_mask(sample, (cfg.volume.pc_range if recon.volume is not None
                                                  else cfg.ambiguity.volume_range))
            conf = sample.pseudo_conf
            kwargs = dict(comp_rgb=extra.rgb, comp_target_rgb=sample.inputs.images, comp_depth=extra.depth,
                          comp_target_depth=sample.pseudo_depth, ambiguity_mask=mask, depth_weights=conf)
        terms = self.loss(full.rgb, sample.targets.images, **kwargs)
        if recon.mask_logits is not None:
            terms = self._learned_mask_term(model, recon, sample, terms)
        return terms

    def _learned_mask_term(self, model, recon, sample: Sample, terms: dict) -> dict:
        """BCE of the learned mask head towards the oracle error mask of G_base at the input views."""
        from focusgs_warp.model.queries import oracle_target

        amb = getattr(model, "module", model).config.ambiguity
        target = oracle_target(recon, sample, amb.oracle_top_fraction).to(recon.mask_logits.dtype)
        bce = torch.nn.functional.binary_cross_entropy_with_logits(recon.mask_logits, target)
        terms = dict(terms, mask_bce=bce)
        terms["total"] = terms["total"] + amb.learned_mask_weight * bce
        return terms
