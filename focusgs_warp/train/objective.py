"""One training step's loss: reconstruct a sample, render it, apply the FocusGS objective.

- G_final = G_base U extra is rendered at every target view (18 for driving samples) and compared with
  the target images (full L1 + LPIPS).
- The extra Gaussians alone (G_comp, or the Omni-like volume Gaussians) are rendered at the *input*
  views, where the 2D mask is defined, for the masked terms: masked L1, masked LPIPS and masked depth
  against the pseudo metric depth (robust or confidence-weighted: ``loss.comp_depth``; GT depth is never
  used for training).
- With ``loss.comp_views="targets"`` the extra Gaussians are rendered at every target view too (one launch
  for targets + inputs): the RGB terms use the targets, each with its own mask from the detached G_final
  render (:func:`target_masks`), the depth term stays at the inputs (the only views with pseudo depth).
  ``comp_views="novel"`` is the same at the novel targets only, so G_comp is never asked to stand alone
  where the pixel-aligned Gaussians already reproduce their own input view.
- The mask is the one the queries were lifted from (the ambiguity manifold for FocusGS, the variant's
  mask for the mask rows, the manifold for random-volume queries); for the Omni-like row it is
  Omni-Scene's: input pixels whose pseudo-depth point lies inside the volume range.
- With ``loss.comp_render="union"`` the masked terms at the inputs render G_final (with the sky) instead of the
  extra Gaussians alone.
- ``loss.comp_off_last=N`` leaves the masked terms out for the last N steps of the run (Omni-Scene's schedule);
  the objective then needs ``progress`` (the trainer's step and ``max_steps``).
- ``loss.lambda_sky`` (with ``model.sky``) adds the mean BCE pushing G_final's alpha to 0 at the input views'
  pixels whose pseudo depth is at least ``loss.sky_min_depth`` (:func:`sky_alpha_term`; the re-rendered input
  targets' alpha, matched to the inputs by pose), so the full L1 there trains the sky head rather than Gaussians
  left at the pseudo depth's far value. ``loss.lambda_sky_rgb`` adds the mean L1 of the sky alone against the
  input images at the same pixels (:func:`sky_rgb_term`), which trains the sky head and leaves the Gaussians be.
- A row with a learned mask head adds ``loss.learned_mask_weight * BCE(head logits, oracle error mask of G_base)``.
"""

from __future__ import annotations

import torch

from focusgs_warp.data.sample import Sample, Views
from focusgs_warp.geometry import pixel_rays
from focusgs_warp.model.decoder import Render, render
from focusgs_warp.model.query_sources import liftable, manifold_mask, mask_head_loss
from focusgs_warp.train.losses import CompRender, CompViews


def points_in_range(views: Views, depth: torch.Tensor, volume_range) -> torch.Tensor:
    """Pixels [V, H, W] of ``views`` whose point at camera-z ``depth`` [V, H, W] lies inside ``volume_range``."""
    origins, dirs = pixel_rays(views.Ks, views.viewmats, views.height, views.width)
    pts = origins + depth[..., None] * dirs
    lo = torch.tensor(volume_range[:3], dtype=pts.dtype, device=pts.device)
    hi = torch.tensor(volume_range[3:], dtype=pts.dtype, device=pts.device)
    return ((pts >= lo) & (pts <= hi)).all(-1) & (depth > 0)


def volume_range_mask(sample: Sample, volume_range) -> torch.Tensor:
    """Input pixels whose pseudo-depth point lies inside ``volume_range`` (Omni-Scene's volume-loss mask)."""
    return points_in_range(sample.inputs, sample.pseudo_depth, volume_range)


UNCOVERED_ALPHA = 0.5
"""A target pixel that G_final covers with less alpha than this is a hole: ambiguous by definition."""


def target_masks(config, full: Render, targets: Views, *, volume: bool) -> torch.Tensor:
    """Per-target masks [V_t, H, W] of the extra Gaussians' RGB terms (``comp_views="targets"``), no gradient.

    From the detached G_final render at each target: its expected depth's ambiguity manifold with the
    query rule (``ambiguity`` options: scaled tau_g, clip, pixels beyond the clip left out), plus the
    pixels it leaves uncovered (alpha < ``UNCOVERED_ALPHA``: disocclusions). For the Omni-like row
    (``volume``) it is Omni-Scene's rule on the rendered depth: points inside the volume range.
    """
    with torch.no_grad():
        alpha, depth = full.alpha.detach().float(), full.expected_depth.detach().float()
        if volume:
            return points_in_range(targets, depth, config.volume.pc_range)
        _, valid = liftable(depth, config.ambiguity)
        return (manifold_mask(depth, config.ambiguity) & valid) | (alpha < UNCOVERED_ALPHA)


def concat_views(a: Views, b: Views) -> Views:
    """The views of ``a`` then those of ``b`` (same image size)."""
    return Views(images=torch.cat([a.images, b.images]), Ks=torch.cat([a.Ks, b.Ks]),
                 viewmats=torch.cat([a.viewmats, b.viewmats]))


def novel_indices(sample: Sample) -> list[int]:
    """Indices of the targets flagged novel (``comp_views="novel"``); an error when there are none."""
    index = [i for i, is_novel in enumerate(sample.novel) if is_novel]
    if not index:
        raise ValueError("sample.novel: comp_views='novel' needs at least one target flagged novel, got "
                         f"{sample.novel!r}")
    return index


def input_target_indices(sample: Sample) -> list[int]:
    """For each input view, the index of the target that re-renders it (not novel, same Ks and viewmat); an
    error when one has none. All pairs are compared at once with one host read (no sync per pair on CUDA)."""
    ins, tgt = sample.inputs, sample.targets
    if len(sample.novel) != tgt.count:
        raise ValueError(f"sample.novel: loss.lambda_sky needs a novel flag per target ({tgt.count}), got "
                         f"{len(sample.novel)}")
    same_pose = (tgt.viewmats[None] - ins.viewmats[:, None]).abs().flatten(2).amax(-1) <= 1e-5
    same_k = (tgt.Ks[None] - ins.Ks[:, None]).abs().flatten(2).amax(-1) <= 1e-3
    not_novel = torch.tensor([not n for n in sample.novel], dtype=torch.bool)
    match = (same_pose & same_k).cpu() & not_novel[None]  # [V_in, V_t]
    index = []
    for i, row in enumerate(match.tolist()):
        if not any(row):
            raise ValueError(f"sample.targets: loss.lambda_sky needs every input view among the targets (flagged not "
                             f"novel, same Ks and viewmat), input {i} has none")
        index.append(row.index(True))
    return index


def input_sky_pixels(sample: Sample, min_depth: float) -> torch.Tensor:
    """Input pixels [V_in, H, W] whose pseudo depth is at least ``min_depth`` [m]: sky to the depth network."""
    if sample.pseudo_depth is None:
        raise ValueError("sample.pseudo_depth: loss.lambda_sky and loss.lambda_sky_rgb find the sky from the input "
                         "views' pseudo depth, got None")
    return sample.pseudo_depth >= min_depth


def sky_alpha_term(full: Render, sample: Sample, min_depth: float) -> torch.Tensor:
    """Mean BCE of G_final's alpha towards 0 over input pixels whose pseudo depth is at least ``min_depth`` [m]
    (0 when there are none); ``full`` is G_final rendered at ``sample.targets``."""
    sky = input_sky_pixels(sample, min_depth)
    alpha = full.alpha[input_target_indices(sample)].float()[sky]
    if alpha.numel() == 0:
        return full.alpha.sum() * 0.0
    # BCE(alpha, 0) = -log(1 - alpha), written out (F.binary_cross_entropy refuses CUDA autocast); alpha is
    # kept below 1 - 1e-6 so a fully opaque pixel's gradient stays finite (torch's BCE caps the log instead).
    return -torch.log1p(-alpha.clamp(max=1.0 - 1e-6)).mean()


def sky_rgb_term(sky_model, sample: Sample, min_depth: float) -> torch.Tensor:
    """Mean L1 over pixels and channels between the sky alone (a :class:`focusgs_warp.model.sky.Sky`) and the
    input images at input pixels whose pseudo depth is at least ``min_depth`` [m] (0 when there are none)."""
    sky = input_sky_pixels(sample, min_depth)
    colour = sky_model.at(sample.inputs)
    if not bool(sky.any()):
        return colour.sum() * 0.0
    return (colour[sky] - sample.inputs.images[sky].to(colour.dtype)).abs().mean()


class Objective:
    """``objective(model, sample) -> (loss, scalars)`` for :class:`focusgs_warp.train.trainer.Trainer`."""

    def __init__(self, loss, progress=None) -> None:
        """``progress``: ``() -> (step, max_steps)`` of the run, required with ``loss.comp_off_last > 0``."""
        if loss.config.comp_off_last and progress is None:
            raise ValueError("progress: loss.comp_off_last > 0 needs the run's () -> (step, max_steps), got None")
        self.loss = loss
        self.progress = progress

    def comp_on(self) -> bool:
        """Whether the masked terms of the extra Gaussians are in this step's loss (``loss.comp_off_last``)."""
        off = self.loss.config.comp_off_last
        if not off:
            return True
        step, max_steps = self.progress()
        return step < max_steps - off

    def __call__(self, model, sample: Sample):
        recon = model(sample)
        terms = self.terms(model, recon, sample)
        logged = {k: v.detach().float().reshape(()) for k, v in terms.items()}
        if recon.mask is not None:
            logged["mask_fraction"] = recon.mask.float().mean()
        scalars = dict(zip(logged, torch.stack(list(logged.values())).tolist()))  # one host read, not one per term
        scalars.update({f"count_{k}": float(n) for k, n in recon.counts().items()})
        return terms["total"], scalars

    def terms(self, model, recon, sample: Sample) -> dict[str, torch.Tensor]:
        full = recon.render(sample.targets)
        kwargs = self._comp_inputs(model, recon, sample, full) if recon.extra is not None and self.comp_on() else {}
        terms = self.loss(full.rgb, sample.targets.images, **kwargs)
        if self.loss.config.lambda_sky > 0 or self.loss.config.lambda_sky_rgb > 0:
            terms = self._sky_terms(recon, sample, full, terms)
        if recon.mask_logits is not None:
            terms = self._learned_mask_term(model, recon, sample, terms)
        return terms

    def _comp_inputs(self, model, recon, sample: Sample, full: Render) -> dict:
        """Keyword inputs of the loss's G_comp (or volume) terms; see the module docstring."""
        if sample.pseudo_depth is None:
            raise ValueError("sample.pseudo_depth: the masked depth term needs pseudo depth of the input views")
        cfg = getattr(model, "module", model).config
        mask = recon.mask
        if mask is None:
            mask = volume_range_mask(sample, (cfg.volume.pc_range if recon.volume is not None
                                              else cfg.ambiguity.volume_range))
        # the depth G_base was placed at (model.pixel.depth_align corrects the views' scales) where the model read one
        target_depth = sample.pseudo_depth if recon.pseudo_depth is None else recon.pseudo_depth.detach()
        depth_in = dict(comp_target_depth=target_depth, depth_weights=sample.pseudo_conf)
        if self.loss.config.comp_views is CompViews.INPUTS:
            union = self.loss.config.comp_render is CompRender.UNION
            extra = recon.render(sample.inputs) if union else render(recon.extra, sample.inputs)
            return dict(comp_rgb=extra.rgb, comp_target_rgb=sample.inputs.images, comp_depth=extra.depth,
                        ambiguity_mask=mask, **depth_in)
        masks = target_masks(cfg, full, sample.targets, volume=recon.volume is not None)
        targets = sample.targets
        if self.loss.config.comp_views is CompViews.NOVEL:
            novel = novel_indices(sample)
            targets, masks = targets.select(novel), masks[novel]
        n_t = targets.count
        extra = render(recon.extra, concat_views(targets, sample.inputs))
        return dict(comp_rgb=extra.rgb[:n_t], comp_target_rgb=targets.images, comp_depth=extra.depth[n_t:],
                    ambiguity_mask=masks, depth_mask=mask, **depth_in)

    def _sky_terms(self, recon, sample: Sample, full: Render, terms: dict) -> dict:
        """``loss.lambda_sky`` times :func:`sky_alpha_term` (``sky_alpha``) and ``loss.lambda_sky_rgb`` times
        :func:`sky_rgb_term` (``sky_rgb``), each added to the total when its weight is > 0."""
        cfg = self.loss.config
        if recon.sky is None:
            raise ValueError("loss.lambda_sky, loss.lambda_sky_rgb: the sky terms need a predicted sky (model.sky), "
                             "got none; without one the pixels the opacity term clears would render black")
        terms = dict(terms)
        if cfg.lambda_sky > 0:
            terms["sky_alpha"] = sky_alpha_term(full, sample, cfg.sky_min_depth)
            terms["total"] = terms["total"] + cfg.lambda_sky * terms["sky_alpha"]
        if cfg.lambda_sky_rgb > 0:
            terms["sky_rgb"] = sky_rgb_term(recon.sky, sample, cfg.sky_min_depth)
            terms["total"] = terms["total"] + cfg.lambda_sky_rgb * terms["sky_rgb"]
        return terms

    def _learned_mask_term(self, model, recon, sample: Sample, terms: dict) -> dict:
        """BCE of the learned mask head towards the oracle error mask of G_base at the input views."""
        bce = mask_head_loss(recon, sample, getattr(model, "module", model).config.ambiguity)
        terms = dict(terms, mask_bce=bce)
        terms["total"] = terms["total"] + self.loss.config.learned_mask_weight * bce
        return terms
