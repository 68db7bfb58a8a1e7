"""Query sources: where the completion queries come from, in one place.

A :class:`QuerySource` names a 2D mask generator in :data:`MASKS`; every mask goes through the same
clip rule, lifting and sampling (:func:`sample_anchors` -> :class:`Anchors`), so the rows differ only in
where the mask comes from. ``random_volume`` (row (c)) draws N_q points uniformly in
``ambiguity.volume_range`` instead (its mask, the manifold, still feeds the masked losses). An empty mask
falls back to the segments of all pixels with valid depth (``Anchors.used_fallback``). The ``learned``
source reads the logits of a small head on the pixel features (:func:`mask_head`), trained towards the
oracle error mask (:func:`mask_head_loss`; its weight is ``loss.learned_mask_weight``).

Localization depth: the base's predicted depth, detached, clipped to ``ambiguity.depth_range`` (the
paper's [0, 100] m). With ``ambiguity.lift_clipped`` (default) the clipped depth is also what is lifted,
and pixels at or beyond the clip (sky, pseudo-depth holes at 0) are left out of every mask before lifting,
so no query lands beyond the far clip and the sky does not take the budget. The threshold is
``ambiguity.threshold(W)`` (tau_g scaled with the pixel footprint).

To add a source: a member of :class:`QuerySource`, a ``_<name>_mask(inputs) -> [V, H, W] bool`` below and
its entry in :data:`MASKS` (a table row using it: ``model.query_source: <name>`` in its
``configs/row/<row>.yaml``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np
import torch
from torch import nn

from focusgs_warp import paper
from focusgs_warp.checks import check_finite_float, check_positive_int, check_tensor
from focusgs_warp.config import check_fields
from focusgs_warp.data.sample import Sample
from focusgs_warp.model.decoder import render
from focusgs_warp.ops.ambiguity import ambiguity_mask, check_depth_range, check_kernel_size, dilate_mask
from focusgs_warp.ops.lifting import lift_segments
from focusgs_warp.ops.sampling import sample_queries


class QuerySource(str, Enum):
    """Where the completion queries come from."""

    MANIFOLD = "manifold"  # ours: the depth-gradient ambiguity manifold, lifted to ray segments
    RANDOM_VOLUME = "random_volume"  # row (c): uniform in the scene volume
    RANDOM_MASK = "random_mask"  # a random 2D mask with the manifold's density, lifted
    RGB_EDGE = "rgb_edge"  # Canny edges of the input images (dilated like the manifold), lifted
    ORACLE = "oracle"  # top-error pixels of the base render versus the input images, lifted
    LEARNED = "learned"  # a small head on the pixel features predicts the mask (trained towards the oracle mask)


class QueryWeighting(str, Enum):
    """How queries are spread over the lifted segments (the ``weighting`` of ``ops.sampling.sample_queries``,
    whose ``WEIGHTINGS`` a test keeps equal to these values)."""

    PIXEL = "pixel"  # the same expected number per masked pixel (the budget follows the 2D manifold)
    LENGTH = "length"  # uniform over the union of segments (the paper's U(O_3d))


class QueryDraw(str, Enum):
    """How the queries' choices are realised (the ``draw`` of ``ops.sampling.sample_queries``, whose ``DRAWS`` a
    test keeps equal to these values); both give the same distribution."""

    CDF = "cdf"  # inverse CDF in the segments' order: a small change of the mask moves most queries
    RACE = "race"  # per-segment Poisson races keyed by (view, pixel): a small change moves few queries


@dataclass(frozen=True)
class AmbiguityConfig:
    """Ambiguity localization and query sampling (paper Sec. "Geometric Ambiguity Localization")."""

    tau_g: float = 3.0
    """Gradient threshold on the central-difference depth gradient [m per pixel step] (paper: 3, at 224x400)."""
    tau_g_reference_width: int | None = paper.RESOLUTION[1]
    """Image width at which ``tau_g`` holds; at width W the threshold is ``tau_g * reference / W``, so a slope
    (whose gradient per pixel step grows as pixels get coarser) stays below it at every resolution. None uses
    ``tau_g`` as it is at every width. (Jumps smaller than the scaled threshold are then missed at low
    resolution: at 56x100 only jumps of >= 12 m count; that is the price of not marking ground slopes.)"""
    kernel_size: int = 3
    """Side of the square dilation window, odd (paper: 3)."""
    depth_range: tuple[float, float] = (0.0, 100.0)
    """Depth is clipped to this range before the gradient [m] (paper: [0, 100])."""
    kappa_rel: float = 0.1
    """Segment half-length relative to depth: Delta = kappa_rel d + kappa_abs (paper gives none)."""
    kappa_abs: float = 0.5
    """Absolute part of the segment half-length [m]."""
    lift_clipped: bool = True
    """Lift the depth clipped to ``depth_range`` and leave out pixels at or beyond the clip (sky, holes), so
    no query lands past the far clip. False lifts the raw depth of every masked pixel (sky at 200 m gets 41 m
    segments)."""
    query_weighting: QueryWeighting = QueryWeighting.PIXEL
    """How queries are spread over the lifted segments: "pixel" = the same expected number per masked pixel
    (the budget follows the 2D manifold), "length" = uniform over the union of segments (the paper's
    U(O_3d); far pixels get ~d/10 times more). See focusgs_warp.ops.sampling."""
    query_draw: QueryDraw = QueryDraw.RACE
    """How the N_q choices are drawn, with the same distribution: "race" (each segment's own seeded Poisson race,
    so queries move little when the mask changes a little, e.g. between precisions or frames) or "cdf" (inverse CDF
    over the segments in pixel order; the default before 2026-12-21). See focusgs_warp.ops.sampling, "Draws"."""
    oracle_top_fraction: float = 0.1
    """Oracle mask: this fraction of highest-error pixels per view."""
    volume_range: tuple[float, float, float, float, float, float] = (-50.0, -50.0, -3.0, 50.0, 50.0, 12.0)
    """Box for ``random_volume`` queries, (x0, y0, z0, x1, y1, z1) [m] (Omni-Scene's pc_range)."""

    def threshold(self, width: int) -> float:
        """The gradient threshold [m per pixel step] at image width ``width``."""
        if self.tau_g_reference_width is None:
            return self.tau_g
        return self.tau_g * self.tau_g_reference_width / width

    def __post_init__(self) -> None:
        check_fields(self)
        check_kernel_size(self.kernel_size)
        check_depth_range(self.depth_range)
        check_finite_float("tau_g", self.tau_g, minimum=0.0)
        if self.tau_g_reference_width is not None:
            check_positive_int("tau_g_reference_width", self.tau_g_reference_width)
        check_finite_float("kappa_rel", self.kappa_rel, minimum=0.0)
        check_finite_float("kappa_abs", self.kappa_abs, minimum=0.0)
        check_finite_float("oracle_top_fraction", self.oracle_top_fraction, minimum=0.0, strict=True)
        if self.oracle_top_fraction > 1:
            raise ValueError(f"oracle_top_fraction: expected a fraction in (0, 1], got {self.oracle_top_fraction}")
        lo, hi = self.volume_range[:3], self.volume_range[3:]
        if not all(a < b for a, b in zip(lo, hi)):
            raise ValueError(f"volume_range: expected (x0, y0, z0, x1, y1, z1) with x0 < x1 etc., got {self.volume_range}")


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


def liftable_manifold(depth: torch.Tensor, amb) -> torch.Tensor:
    """The pixels [V, H, W] the query rule of ``amb`` lifts from ``depth``: O_d where the depth may be lifted
    (the eval's ambiguity regions, from the targets' ground-truth depth)."""
    return manifold_mask(depth, amb) & liftable(depth, amb)[1]


def random_mask(like: torch.Tensor, *, density: float | None = None,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniformly random mask with a fixed number of pixels per view.

    Args:
        like: ``[V, H, W]`` bool; with ``density=None`` view v gets exactly ``like[v].sum()`` pixels (matched
            density), otherwise ``round(density * H * W)`` pixels per view.
        density: fraction in [0, 1] or None.
        generator: CPU ``torch.Generator`` (draws are made on the CPU, then moved to ``like``'s device).

    Returns:
        ``[V, H, W]`` bool on ``like``'s device.
    """
    check_tensor("like", like, ("V", "H", "W"), dtype=torch.bool)
    v, h, w = like.shape
    if density is None:
        counts = like.flatten(1).sum(1).cpu()
    else:
        density = check_finite_float("density", density, minimum=0.0)
        if density > 1.0:
            raise ValueError(f"density: expected a fraction in [0, 1], got {density}")
        counts = torch.full((v,), round(density * h * w), dtype=torch.int64)
    scores = torch.rand(v, h * w, generator=generator, dtype=torch.float64)
    ranks = torch.argsort(torch.argsort(scores, dim=1), dim=1)
    return (ranks < counts[:, None]).reshape(v, h, w).to(like.device)


def _to_uint8_grey(images: torch.Tensor) -> np.ndarray:
    arr = images.detach().cpu()
    if arr.dtype != torch.uint8:
        arr = (arr.float().clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    arr = arr.numpy()
    return np.stack([cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY) for img in arr])


def rgb_edge_mask(images: torch.Tensor, *, low_threshold: float = 100.0, high_threshold: float = 200.0,
                  kernel_size: int = 3) -> torch.Tensor:
    """OpenCV Canny edges of each view's grey image, dilated like the ambiguity mask.

    Args:
        images: ``[V, H, W, 3]`` RGB, uint8 or float in [0, 1] (floats are clamped, scaled by 255 and rounded).
        low_threshold, high_threshold: Canny hysteresis thresholds on the 0-255 grey scale.
        kernel_size: odd side of the square dilation (same rule as ``ambiguity_mask``; 1 = raw edges).

    Returns:
        ``[V, H, W]`` bool on ``images``' device.
    """
    check_tensor("images", images, ("V", "H", "W", 3))
    if images.dtype != torch.uint8 and not images.dtype.is_floating_point:
        raise TypeError(f"images: expected uint8 or a float dtype, got {images.dtype}")
    low = check_finite_float("low_threshold", low_threshold, minimum=0.0)
    high = check_finite_float("high_threshold", high_threshold, minimum=low)
    check_kernel_size(kernel_size)
    grey = _to_uint8_grey(images)
    edges = np.stack([cv2.Canny(g, low, high) > 0 for g in grey]) if len(grey) else np.zeros(
        images.shape[:3], dtype=bool)
    return dilate_mask(torch.from_numpy(edges).to(images.device), kernel_size=kernel_size)


def oracle_error_mask(render: torch.Tensor, gt: torch.Tensor, *, top_fraction: float = 0.1) -> torch.Tensor:
    """The highest-error pixels of each view: exactly ``ceil(top_fraction * H * W)`` per view.

    The per-pixel error is the mean absolute difference over the channels. Threshold rule: pixels are ranked
    by error (ties broken by the lower flat index ``y * W + x``) and the top fraction is kept, so the mask
    has the same density in every view whatever the error scale.

    Args:
        render, gt: ``[V, H, W, C]`` float images (same range, e.g. RGB in [0, 1]).
        top_fraction: kept fraction in (0, 1].

    Returns:
        ``[V, H, W]`` bool on ``render``'s device.
    """
    dims: dict[str, int] = {}
    check_tensor("render", render, ("V", "H", "W", "C"), dims=dims, finite=True)
    check_tensor("gt", gt, ("V", "H", "W", "C"), dims=dims, device=render.device, finite=True)
    if not render.dtype.is_floating_point or not gt.dtype.is_floating_point:
        raise TypeError(f"render, gt: expected float images, got {render.dtype} and {gt.dtype}")
    if render.shape[-1] < 1:
        raise ValueError(f"render: expected at least one channel, got shape {list(render.shape)}")
    top_fraction = check_finite_float("top_fraction", top_fraction, minimum=0.0, strict=True)
    if top_fraction > 1.0:
        raise ValueError(f"top_fraction: expected a fraction in (0, 1], got {top_fraction}")
    v, h, w, _ = render.shape
    count = math.ceil(top_fraction * h * w)
    error = (render.double() - gt.double()).abs().mean(-1).reshape(v, h * w)
    order = torch.sort(-error, dim=1, stable=True).indices[:, :count]
    mask = torch.zeros(v, h * w, dtype=torch.bool, device=render.device)
    mask.scatter_(1, order, True)
    return mask.reshape(v, h, w)


# ------------------------------------------------------------------------------------------------
# the table: source -> 2D mask


@dataclass(frozen=True)
class MaskInputs:
    """What a mask generator may read: the options, the detached predicted depth [V, H, W] (m, unclipped),
    the reconstruction so far (G_base, the learned head's logits), the sample and the RNG."""

    amb: AmbiguityConfig
    depth: torch.Tensor
    recon: object
    sample: Sample
    generator: torch.Generator | None


def _manifold_mask(x: MaskInputs) -> torch.Tensor:
    return manifold_mask(x.depth, x.amb)


def _random_mask(x: MaskInputs) -> torch.Tensor:
    return random_mask(manifold_mask(x.depth, x.amb), generator=x.generator)


def _rgb_edge_mask(x: MaskInputs) -> torch.Tensor:
    return rgb_edge_mask(x.sample.inputs.images, kernel_size=x.amb.kernel_size)


def _oracle_mask(x: MaskInputs) -> torch.Tensor:
    return oracle_target(x.recon, x.sample, x.amb.oracle_top_fraction)


def _learned_mask(x: MaskInputs) -> torch.Tensor:
    return x.recon.mask_logits.detach() > 0  # sigmoid(logit) > 0.5


MASKS: dict[QuerySource, Callable[[MaskInputs], torch.Tensor]] = {
    QuerySource.MANIFOLD: _manifold_mask,
    QuerySource.RANDOM_VOLUME: _manifold_mask,  # the masked losses' mask; the queries ignore it
    QuerySource.RANDOM_MASK: _random_mask,
    QuerySource.RGB_EDGE: _rgb_edge_mask,
    QuerySource.ORACLE: _oracle_mask,
    QuerySource.LEARNED: _learned_mask,
}
"""Each source's 2D mask [V, H, W] (before the clip rule)."""

VOLUME_SOURCES = frozenset({QuerySource.RANDOM_VOLUME})
"""Sources whose queries are uniform in ``ambiguity.volume_range`` rather than lifted from their mask."""

HEAD_SOURCES = frozenset({QuerySource.LEARNED})
"""Sources that need the learned mask head (:func:`mask_head`)."""


def query_mask(config, recon, sample: Sample, generator) -> torch.Tensor:
    """The 2D mask [V, H, W] of ``config.query_source`` (a FocusGSConfig), before the clip rule."""
    inputs = MaskInputs(amb=config.ambiguity, depth=recon.depth.detach().float(), recon=recon, sample=sample,
                        generator=generator)
    return MASKS[config.query_source](inputs)


def oracle_target(recon, sample: Sample, top_fraction: float) -> torch.Tensor:
    """Top-error pixels of G_base rendered at the input views, no gradient (the learned head's target)."""
    views = sample.inputs
    with torch.no_grad():
        out = render(recon.base.detach(), views)
    return oracle_error_mask(out.rgb, views.images, top_fraction=top_fraction)


def mask_head(channels: int) -> nn.Module:
    """The learned source's head: pixel features [V, channels, H, W] -> mask logits [V, 1, H, W]."""
    return nn.Sequential(nn.Conv2d(channels, 16, 3, padding=1), nn.GELU(), nn.Conv2d(16, 1, 1))


def mask_head_loss(recon, sample: Sample, amb: AmbiguityConfig) -> torch.Tensor:
    """BCE of the head's logits towards the oracle error mask of G_base at the input views."""
    target = oracle_target(recon, sample, amb.oracle_top_fraction).to(recon.mask_logits.dtype)
    return nn.functional.binary_cross_entropy_with_logits(recon.mask_logits, target)


# ------------------------------------------------------------------------------------------------
# mask -> anchors


@dataclass(frozen=True)
class Anchors:
    """The sampled query anchors of one sample.

    Attributes:
        positions: [N_q, 3] world points [m], in G_base's dtype and device.
        mask: the 2D mask the queries were lifted from (after the clip rule), bool [V, H, W].
        n_segments: number of lifted segments (0 when the fallback was used or nothing was lifted).
        used_fallback: True when the mask was empty and queries came from all pixels' segments.
    """

    positions: torch.Tensor
    mask: torch.Tensor
    n_segments: int = 0
    used_fallback: bool = False


def sample_anchors(config, recon, sample: Sample, generator) -> Anchors:
    """N_q anchors of ``config`` (a FocusGSConfig) for ``recon`` (its G_base, depth and mask logits are read)."""
    n_q = config.completion.n_queries
    means = recon.base.means
    amb = config.ambiguity
    depth, valid = liftable(recon.depth.detach().float(), amb)
    mask = query_mask(config, recon, sample, generator) & valid
    if config.query_source in VOLUME_SOURCES:
        box = torch.tensor(amb.volume_range, dtype=torch.float32)
        u = torch.rand(n_q, 3, generator=generator)
        return Anchors(positions=(box[:3] + u * (box[3:] - box[:3])).to(means.device, means.dtype), mask=mask)
    views = sample.inputs
    kw = dict(kappa_rel=amb.kappa_rel, kappa_abs=amb.kappa_abs)
    segments = lift_segments(depth, mask, views.Ks.float(), views.viewmats.float(), **kw)

    def everywhere():  # evaluated only for an empty mask; an all-sky sample lifts every pixel at the clip
        return lift_segments(depth, valid if bool(valid.any()) else torch.ones_like(valid), views.Ks.float(),
                             views.viewmats.float(), **kw)

    samples = sample_queries(segments, n_q, generator=generator, fallback=everywhere,
                             weighting=amb.query_weighting.value, draw=amb.query_draw.value)
    return Anchors(positions=samples.positions.to(means.dtype), mask=mask,
                   n_segments=0 if samples.used_fallback else segments.count, used_fallback=samples.used_fallback)


__all__ = [
    "AmbiguityConfig", "Anchors", "HEAD_SOURCES", "MASKS", "MaskInputs", "QueryDraw", "QuerySource", "VOLUME_SOURCES",
    "liftable", "liftable_manifold", "manifold_mask", "mask_head", "mask_head_loss", "oracle_error_mask",
    "oracle_target", "query_mask", "random_mask", "rgb_edge_mask", "sample_anchors",
]
