"""Training objective of FocusGS (paper "Training Objectives").

    L      = L1_full + lambda_lpips * LPIPS_full + lambda_comp * L_comp
    L_comp = L1_comp + lambda_comp_lpips * LPIPS_comp + lambda_comp_depth * Depth_comp

The full terms compare renders of G_final = G_base U G_comp with the target images. The comp terms use
images and depths rendered from G_comp alone and the 2D ambiguity mask O_d (pixels with mask 1 only):

- ``comp_l1``: mean |rgb - target| over masked pixels and the 3 channels.
- ``comp_lpips``: with ``masked_lpips="masked_image"`` (default, as Omni-Scene's masked volume LPIPS)
  LPIPS(rgb * m, target * m), i.e. both images zeroed outside the mask, averaged over views; with
  ``"spatial"`` the per-pixel LPIPS map averaged over the masked pixels. The first keeps the unmasked
  background of a G_comp-only render (mostly empty) out of the comparison entirely; the second also
  sees the context around the mask through VGG's receptive field.
- ``comp_depth``: mean |depth - target_depth| [m] over masked pixels, optionally weighted (e.g. by the
  pseudo-depth confidence, as Omni-Scene's depth loss). Pass the rasterizer's accumulated depth
  (docs/conventions.md), so a pixel is penalised both for a wrong depth and for too little coverage.

An empty mask gives 0 for every masked term (a defined value, not an error: a sample may have no
ambiguity). When LPIPS is unavailable (lpips package or local VGG weights missing) the LPIPS terms are
left out of the dictionary after one warning, unless ``lpips_required`` makes that an error.
Options beyond the paper's text (measured choices, see the README):

- ``comp_views``: where G_comp's own terms are taken. ``"inputs"`` (the paper, literally: O_d lives on the
  input views) or ``"targets"``: the RGB terms at every target view (novel ones included), each with its
  own mask from its rendered depth (focusgs_warp.train.objective), the depth term at the input views;
  ``"novel"``: the same at the novel targets only (the re-rendered inputs left out).
- ``comp_render``: what the masked terms render. ``"alone"`` (the paper): G_comp alone on black. ``"union"``:
  G_final (with the sky) at the input views, so the masked terms up-weight the mask's pixels in the final render,
  where G_base and G_comp share them, instead of asking G_comp to reproduce them by itself. Only with
  ``comp_views="inputs"``.
- ``comp_depth``: ``"confidence"`` weights |depth error| by the pseudo-depth confidence (Omni-Scene), which
  is lowest exactly inside the ambiguity mask; ``"robust"`` is unweighted over pixels with a valid pseudo
  depth and uses ``c log(1 + |e| / c)`` (``c = comp_depth_scale`` m), so the wrong, blurred pseudo depth
  at edges pulls less than a plain L1 but no pixel is silently down-weighted to nothing.

Weights: lambda_lpips = lambda_comp_lpips = 0.05 and lambda_comp_depth = 0.01 follow Omni-Scene's fused /
volume-branch weights (protocol 1.5); lambda_comp = 1.0 (the paper gives no value).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import torch
import torch.nn as nn

from focusgs_warp.checks import check_tensor
from focusgs_warp.config import check_fields
from focusgs_warp.eval.metrics import LpipsMetric


class MaskedLpips(str, Enum):
    """How the masked LPIPS of L_comp is formed (module docstring)."""

    MASKED_IMAGE = "masked_image"  # LPIPS(rgb * m, target * m), both images zeroed outside the mask
    SPATIAL = "spatial"  # the per-pixel LPIPS map averaged over the masked pixels


class CompRender(str, Enum):
    """What the masked terms of L_comp render (module docstring)."""

    ALONE = "alone"  # the paper: G_comp alone, on black
    UNION = "union"  # G_final = G_base U G_comp (and the sky), inside the same mask


class CompViews(str, Enum):
    """Views at which G_comp's own terms are taken (module docstring)."""

    INPUTS = "inputs"  # the paper: O_d lives on the input views
    TARGETS = "targets"  # the RGB terms at every target view, each with its own mask
    NOVEL = "novel"  # as TARGETS at the novel targets only


class CompDepth(str, Enum):
    """The masked depth term of L_comp (module docstring)."""

    ROBUST = "robust"  # c log(1 + |e| / c) over pixels with a valid pseudo depth
    CONFIDENCE = "confidence"  # |e| weighted by the pseudo-depth confidence (Omni-Scene)


@dataclass(frozen=True)
class LossConfig:
    """Weights and options of :class:`FocusGSLoss` (validated on construction)."""

    lambda_lpips: float = 0.05
    """lambda_1: weight of LPIPS on the full renders (Omni-Scene: 0.05)."""
    lambda_comp: float = 1.0
    """lambda_2: weight of L_comp (paper leaves it open; 1.0)."""
    lambda_comp_lpips: float = 0.05
    """lambda_c1: weight of the masked LPIPS inside L_comp (Omni-Scene's volume LPIPS: 0.05)."""
    lambda_comp_depth: float = 0.01
    """lambda_c2: weight of the masked depth L1 [per metre] inside L_comp (Omni-Scene: 0.01)."""
    learned_mask_weight: float = 0.1
    """Weight of the learned mask head's BCE towards the oracle error mask (rows whose query source has a
    head, ``mask_learned``; focusgs_warp.model.query_sources)."""
    masked_lpips: MaskedLpips = MaskedLpips.MASKED_IMAGE
    """How the masked LPIPS is formed: "masked_image" or "spatial" (see the module docstring)."""
    comp_views: CompViews = CompViews.INPUTS
    """Views of G_comp's own terms: "inputs" (the paper), "targets" or "novel" (module docstring). At tiny scale (CPU, step
    200) "targets" trained to 17.76 dB PSNR vs 19.38 for "inputs" (docs/results/tables_tiny_after_fidelity.md)."""
    comp_render: CompRender = CompRender.ALONE
    """What L_comp's masked terms render at the input views: "alone" (the paper: G_comp alone on black, so it must
    reproduce the masked pixels by itself) or "union" (G_final with the sky: the masked pixels weigh more in the
    loss, and G_base and G_comp share them). On a frozen trained base at the CPU tiny scale "alone" made G_comp
    cost 1.9 dB inside the regions (docs/results/cpu_online_tiny.md, "Completion on a trained base")."""
    comp_depth: CompDepth = CompDepth.ROBUST
    """Masked depth term: "robust" (default) or "confidence" (weighted, Omni-Scene; module docstring). Measured on
    4 bins at 224x400 (docs/results/query_budget.md): inside the mask the pseudo depth's median relative error is
    0.080 vs 0.061 outside, only 1.3x worse, yet its confidence is 0.47 vs 0.72 and 17 % of mask pixels fall
    below 0.1, so confidence weighting all but drops the term exactly where completion acts."""
    comp_depth_scale: float = 1.0
    """``c`` of the robust depth term [m]: errors below it count as L1, far above it logarithmically."""
    comp_off_last: int = 0
    """L_comp switched off for the last ``comp_off_last`` of ``trainer.max_steps`` (G_final then trains on the full
    terms alone), as Omni-Scene switches off its volume-only losses for the last 1,000 iterations (protocol 1.5);
    0 (default) keeps it on throughout, as the paper says nothing of it."""
    lambda_sky: float = 0.0
    """Weight of the sky-opacity term (needs ``model.sky``; focusgs_warp.train.objective): the mean BCE pushing
    G_final's alpha to 0 at input pixels whose pseudo depth is at least ``sky_min_depth``, so the sky head, not
    Gaussians at the far value, paints what the depth network calls sky (Street Gaussians' sky mask loss,
    without a segmentation network). 0 (default) leaves it out, as the paper has no sky."""
    lambda_sky_rgb: float = 0.0
    """Weight of the sky-colour term (needs ``model.sky``): the mean L1 between the predicted sky alone and the
    input images at the same pixels as ``lambda_sky``. It trains the sky head where the inputs see sky, without
    touching the Gaussians (which keep painting the inputs' sky). 0 (default) leaves it out."""
    sky_min_depth: float = 100.0
    """Input pixels with pseudo depth at or beyond this [m] count as sky for ``lambda_sky`` and ``lambda_sky_rgb``
    (default: the far clip of the paper's depth range; the pseudo depth puts sky at 200 m)."""
    lpips_required: bool = False
    """Raise when LPIPS is unavailable instead of dropping its terms with a warning."""
    vgg_weights: str | None = None
    """Local VGG16 weights for LPIPS (else $FOCUSGS_VGG16_WEIGHTS or the torch hub cache)."""

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("lambda_lpips", "lambda_comp", "lambda_comp_lpips", "lambda_comp_depth", "learned_mask_weight",
                     "lambda_sky", "lambda_sky_rgb"):
            if not 0 <= getattr(self, name) < float("inf"):
                raise ValueError(f"{name}: expected a finite number >= 0, got {getattr(self, name)!r}")
        if self.comp_render is CompRender.UNION and self.comp_views is not CompViews.INPUTS:
            raise ValueError(f"comp_render: 'union' is taken at the input views, so it needs comp_views='inputs', "
                             f"got comp_views={self.comp_views.value!r}")
        if self.comp_off_last < 0:
            raise ValueError(f"comp_off_last: expected an integer >= 0 (steps), got {self.comp_off_last!r}")
        if not 0 < self.comp_depth_scale < float("inf"):
            raise ValueError(f"comp_depth_scale: expected a finite number > 0, got {self.comp_depth_scale!r}")
        if not 0 < self.sky_min_depth < float("inf"):
            raise ValueError(f"sky_min_depth: expected a finite number > 0 (m), got {self.sky_min_depth!r}")

    @property
    def uses_lpips(self) -> bool:
        """Whether any LPIPS term has a non-zero weight."""
        return self.lambda_lpips > 0 or (self.lambda_comp > 0 and self.lambda_comp_lpips > 0)


def l1_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over all elements of images [V, H, W, 3]."""
    check_tensor("pred", pred, ("V", "H", "W", 3))
    check_tensor("target", target, tuple(pred.shape))
    return (pred - target).abs().mean()


def _mask_weights(mask: torch.Tensor, shape, dtype) -> torch.Tensor:
    check_tensor("mask", mask, tuple(shape))
    # The paper uses "only pixels with mask values equal to 1": bool masks as they are, others == 1.
    return (mask if mask.dtype == torch.bool else mask == 1).to(dtype)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over pixels with mask 1 and all channels; images [V, H, W, 3], mask [V, H, W]."""
    check_tensor("pred", pred, ("V", "H", "W", 3))
    check_tensor("target", target, tuple(pred.shape))
    m = _mask_weights(mask, pred.shape[:3], pred.dtype)
    return ((pred - target).abs() * m[..., None]).sum() / (3 * m.sum()).clamp_min(1)


def masked_depth_l1(
    depth: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, *, weights: torch.Tensor | None = None,
    robust_scale: float | None = None,
) -> torch.Tensor:
    """Mean (weighted) |depth - target| [m] over pixels with mask 1; all inputs [V, H, W].

    With ``weights`` (e.g. confidence in [0, 1]) the sum of weighted errors is divided by the number of
    masked pixels, so low confidence lowers the term rather than renormalising it. With ``robust_scale``
    ``c`` each error ``e`` counts as ``c log(1 + |e| / c)`` [m] instead of ``|e|``.
    """
    check_tensor("depth", depth, ("V", "H", "W"))
    check_tensor("target_depth", target, tuple(depth.shape))
    m = _mask_weights(mask, depth.shape, depth.dtype)
    err = (depth - target).abs()
    if robust_scale is not None:
        err = robust_scale * torch.log1p(err / robust_scale)
    if weights is not None:
        check_tensor("depth_weights", weights, tuple(depth.shape))
        err = err * weights
    return (err * m).sum() / m.sum().clamp_min(1)


def masked_lpips(
    lpips: LpipsMetric, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, *,
    mode: MaskedLpips = MaskedLpips.MASKED_IMAGE,
) -> torch.Tensor:
    """Masked LPIPS of images [V, H, W, 3] with mask [V, H, W] (``mode`` as in the module docstring)."""
    try:
        mode = MaskedLpips(mode)
    except ValueError:
        raise ValueError(f"mode: expected one of {[m.value for m in MaskedLpips]}, got {mode!r}") from None
    m = _mask_weights(mask, pred.shape[:3], pred.dtype)
    if mode is MaskedLpips.MASKED_IMAGE:
        return lpips(pred * m[..., None], target * m[..., None]).mean()
    return (lpips(pred, target, spatial=True) * m).sum() / m.sum().clamp_min(1)


class FocusGSLoss(nn.Module):
    """The FocusGS objective; holds the (frozen) LPIPS network so ``.to(device)`` moves it."""

    def __init__(self, config: LossConfig = LossConfig()) -> None:
        super().__init__()
        if not isinstance(config, LossConfig):
            raise TypeError(f"config: expected a LossConfig, got {type(config).__name__}")
        self.config = config
        self.lpips = None
        self.lpips_reason = ""
        """Why LPIPS is left out although the config asks for it (empty when it is used or switched off)."""
        if config.uses_lpips:
            metric = LpipsMetric(vgg_weights=config.vgg_weights, required=config.lpips_required)
            self.lpips = metric if metric.available else None
            self.lpips_reason = metric.reason

    @property
    def lpips_available(self) -> bool:
        return self.lpips is not None

    def forward(
        self,
        rgb: torch.Tensor,
        target_rgb: torch.Tensor,
        *,
        comp_rgb: torch.Tensor | None = None,
        comp_target_rgb: torch.Tensor | None = None,
        comp_depth: torch.Tensor | None = None,
        comp_target_depth: torch.Tensor | None = None,
        ambiguity_mask: torch.Tensor | None = None,
        depth_weights: torch.Tensor | None = None,
        depth_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Named loss terms (unweighted) and ``"total"`` (weighted sum).

        Args:
            rgb, target_rgb: renders of G_final and targets, [V, H, W, 3] in [0, 1].
            comp_rgb, comp_depth: RGB [V', H, W, 3] and accumulated depth [V', H, W] rendered from G_comp
                alone at the views where ``ambiguity_mask`` [V', H, W] is defined; omit all comp inputs
                for rows without completion (a), (b).
            comp_target_rgb, comp_target_depth: their targets (same shapes); depth in metres.
            depth_weights: per-pixel weights of the depth term (used with ``comp_depth="confidence"``).
            depth_mask: mask of the depth term when its views differ from the RGB terms' (``comp_views=
                "targets"``: depth at the inputs, RGB at the targets); None uses ``ambiguity_mask``.

        Keys: ``full_l1``, ``full_lpips``, and with completion ``comp_l1``, ``comp_lpips``, ``comp_depth``,
        ``comp`` (= L_comp), then ``total``. LPIPS keys are absent when LPIPS is off or unavailable.
        """
        cfg = self.config
        terms = {"full_l1": l1_loss(rgb, target_rgb)}
        total = terms["full_l1"]
        if self.lpips is not None and cfg.lambda_lpips > 0:
            terms["full_lpips"] = self.lpips(rgb, target_rgb).mean()
            total = total + cfg.lambda_lpips * terms["full_lpips"]
        comp_inputs = (comp_rgb, comp_target_rgb, comp_depth, comp_target_depth, ambiguity_mask)
        if any(t is not None for t in comp_inputs):
            names = ("comp_rgb", "comp_target_rgb", "comp_depth", "comp_target_depth", "ambiguity_mask")
            missing = [n for n, t in zip(names, comp_inputs) if t is None]
            if missing:
                raise ValueError(f"{missing[0]}: required with the other completion inputs, got None")
            comp = self._comp_terms(terms, comp_rgb, comp_target_rgb, comp_depth, comp_target_depth,
                                    ambiguity_mask, depth_weights, depth_mask)
            total = total + cfg.lambda_comp * comp
        terms["total"] = total
        return terms

    def _comp_terms(self, terms, rgb, target_rgb, depth, target_depth, mask, depth_weights, depth_mask) -> torch.Tensor:
        cfg = self.config
        check_tensor("ambiguity_mask", mask, (rgb.shape[0], rgb.shape[1], rgb.shape[2]))
        terms["comp_l1"] = masked_l1(rgb, target_rgb, mask)
        comp = terms["comp_l1"]
        if self.lpips is not None and cfg.lambda_comp_lpips > 0:
            terms["comp_lpips"] = masked_lpips(self.lpips, rgb, target_rgb, mask, mode=cfg.masked_lpips)
            comp = comp + cfg.lambda_comp_lpips * terms["comp_lpips"]
        depth_mask = mask if depth_mask is None else depth_mask
        check_tensor("comp_depth", depth, tuple(depth_mask.shape))
        if cfg.comp_depth is CompDepth.ROBUST:
            valid = target_depth > 0
            as_bool = depth_mask if depth_mask.dtype == torch.bool else depth_mask == 1
            terms["comp_depth"] = masked_depth_l1(depth, target_depth, as_bool & valid,
                                                  robust_scale=cfg.comp_depth_scale)
        else:
            terms["comp_depth"] = masked_depth_l1(depth, target_depth, depth_mask, weights=depth_weights)
        comp = comp + cfg.lambda_comp_depth * terms["comp_depth"]
        terms["comp"] = comp
        return comp
