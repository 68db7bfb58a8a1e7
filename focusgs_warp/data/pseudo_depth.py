"""Seeded stand-ins for the two monocular depth networks Omni-Scene consumes (protocols reference 1.7).

1. :func:`pseudo_metric_depth` imitates **Metric3D-v2** metric depth + confidence (used for the pixel-branch
   depth initialisation, conf-weighted depth supervision and the volume-loss mask). From ground-truth
   camera-z depth it applies, in this order:
   - a per-image scale error ``exp(N(0, scale_sigma))`` and a smooth low-frequency multiplicative field
     (``exp`` of blurred noise, std ``field_sigma``): monocular metric depth is mostly right up to scale;
   - blur at boundaries: the inverse depth is Gaussian-blurred (``blur_px`` at 224x400, scaled with the
     image width), so depth discontinuities become ramps of intermediate "flying" depths;
   - per-pixel multiplicative noise ``N(0, noise_sigma)``;
   - sky (GT depth 0) gets ``sky_depth`` m (networks output a far value there);
   - holes: a few random ellipses (about ``hole_fraction`` of the pixels) set to depth 0.
   The confidence in [0, 1] is ``0.95 exp(-|grad log d_gt| / 0.15) exp(-d / 120 m)``, 0.05 on sky and 0
   in holes: low at depth edges and far away, where the imitation is least reliable.
2. :func:`pseudo_relative_disparity` imitates **Depth-Anything-v2**'s affine-invariant relative disparity:
   ``a / blur(d) + b`` with a random positive per-image ``a`` (normalised so the maximum is about 10) and a
   small shift ``b``, 0 on sky. :func:`relative_depth_from_disparity` then post-processes it exactly as
   Omni-Scene's loader does into the PCC reference in [0, 1].

All functions take and return float32 numpy arrays [H, W]; depth in metres, 0 = no surface. Each seeded
function draws its random numbers first and then calls a deterministic core
(:func:`pseudo_metric_depth_from_noise`, :func:`relative_disparity_from_draws`), so the torch twin in
``focusgs_warp.data.pseudo_depth_torch`` (batched, on any device) is tested against it on the same draws.
"""

from __future__ import annotations

import cv2
import numpy as np

from focusgs_warp.checks import check_finite_float

REFERENCE_WIDTH = 400  # blur widths below are in pixels at this width


def _check_depth(name: str, depth) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"{name}: expected shape [H, W], got {list(depth.shape)}")
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise ValueError(f"{name}: expected finite depths >= 0 (0 = no surface)")
    return depth.astype(np.float32)


def _standardised_blur(white: np.ndarray, sigma_px: float) -> np.ndarray:
    """Zero-mean, unit-std smooth noise [H, W] from white noise [H, W] (float32)."""
    field = cv2.GaussianBlur(white, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return (field - field.mean()) / max(float(field.std()), 1e-6)


def _blurred_inverse_depth(depth: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of 1/depth over surface pixels (sky excluded by normalised convolution)."""
    valid = (depth > 0).astype(np.float32)
    inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), 0.0).astype(np.float32)
    num = cv2.GaussianBlur(inv, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(valid, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0)


def _holes(rng: np.random.Generator, shape: tuple[int, int], fraction: float) -> np.ndarray:
    """Boolean mask [H, W] of a few random ellipses covering about ``fraction`` of the image."""
    h, w = shape
    mask = np.zeros(shape, dtype=np.uint8)
    count = int(rng.integers(2, 6))
    area = fraction * h * w / count
    for _ in range(count):
        aspect = float(rng.uniform(0.5, 2.0))
        a = max(1, int(np.sqrt(area * aspect / np.pi)))
        b = max(1, int(np.sqrt(area / aspect / np.pi)))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.ellipse(mask, centre, (a, b), float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return mask.astype(bool)


def _check_metric_options(**options) -> None:
    for name in ("scale_sigma", "field_sigma", "noise_sigma", "hole_fraction"):
        if name in options:
            check_finite_float(name, options[name], minimum=0.0)
    check_finite_float("blur_px", options["blur_px"], minimum=0.0, strict=True)
    check_finite_float("sky_depth", options["sky_depth"], minimum=0.0, strict=True)


def pseudo_metric_depth(depth_gt, rng: np.random.Generator, *, scale_sigma: float = 0.08,
                        field_sigma: float = 0.04, blur_px: float = 1.5, noise_sigma: float = 0.02,
                        hole_fraction: float = 0.02, sky_depth: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """Metric3D-like depth [H, W] (m, 0 in holes) and confidence [H, W] in [0, 1] from GT depth [H, W].

    Draws, in this order: the log-scale ``N(0, scale_sigma)``, the field's white noise [H, W], the per-pixel
    noise [H, W] and the holes; then applies :func:`pseudo_metric_depth_from_noise`."""
    depth_gt = _check_depth("depth_gt", depth_gt)
    _check_metric_options(scale_sigma=scale_sigma, field_sigma=field_sigma, noise_sigma=noise_sigma,
                          hole_fraction=hole_fraction, blur_px=blur_px, sky_depth=sky_depth)
    h, w = depth_gt.shape
    scale = float(np.exp(rng.normal(0.0, scale_sigma)))
    field_noise = rng.standard_normal((h, w)).astype(np.float32)
    pixel_noise = rng.standard_normal((h, w)).astype(np.float32)
    holes = _holes(rng, (h, w), hole_fraction) if hole_fraction > 0 else np.zeros((h, w), dtype=bool)
    return pseudo_metric_depth_from_noise(depth_gt, scale=scale, field_noise=field_noise, pixel_noise=pixel_noise,
                                          holes=holes, field_sigma=field_sigma, blur_px=blur_px,
                                          noise_sigma=noise_sigma, sky_depth=sky_depth)


def pseudo_metric_depth_from_noise(depth_gt, *, scale: float, field_noise, pixel_noise, holes,
                                   field_sigma: float = 0.04, blur_px: float = 1.5, noise_sigma: float = 0.02,
                                   sky_depth: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """The deterministic part of :func:`pseudo_metric_depth`, given its random draws.

    Args:
        depth_gt: GT camera-z depth [H, W], m (0 = sky).
        scale: the per-image scale factor (``exp`` of the drawn log-scale).
        field_noise: white noise [H, W] that becomes the smooth field (blurred, standardised).
        pixel_noise: standard normal noise [H, W] of the per-pixel multiplicative error.
        holes: bool [H, W], True where the prediction is dropped (depth 0, confidence 0).
    """
    depth_gt = _check_depth("depth_gt", depth_gt)
    _check_metric_options(field_sigma=field_sigma, noise_sigma=noise_sigma, blur_px=blur_px, sky_depth=sky_depth)
    for name, arr in (("field_noise", field_noise), ("pixel_noise", pixel_noise), ("holes", holes)):
        if np.shape(arr) != depth_gt.shape:
            raise ValueError(f"{name}: expected shape {list(depth_gt.shape)}, got {list(np.shape(arr))}")
    h, w = depth_gt.shape
    px = w / REFERENCE_WIDTH
    field = np.exp(field_sigma * _standardised_blur(np.asarray(field_noise, dtype=np.float32), 25.0 * px))
    inv = _blurred_inverse_depth(depth_gt, blur_px * px)
    surface = depth_gt > 0
    blurred = np.where(inv > 0, 1.0 / np.maximum(inv, 1e-6), 0.0)
    noise = 1.0 + noise_sigma * np.asarray(pixel_noise, dtype=np.float32)
    pred = np.where(surface, blurred * scale * field * noise, sky_depth)
    pred = np.maximum(pred, 0.0)
    log_d = np.log(np.where(surface, depth_gt, sky_depth))
    gy, gx = np.gradient(log_d)
    edge = np.sqrt(gx**2 + gy**2) / px
    conf = 0.95 * np.exp(-edge / 0.15) * np.exp(-np.where(surface, pred, 0.0) / 120.0)
    conf = np.where(surface, conf, 0.05)
    holes = np.asarray(holes, dtype=bool)
    pred[holes], conf[holes] = 0.0, 0.0
    return pred.astype(np.float32), np.clip(conf, 0.0, 1.0).astype(np.float32)


def pseudo_relative_disparity(depth_gt, rng: np.random.Generator, *, blur_px: float = 1.0,
                              shift_max: float = 0.05) -> np.ndarray:
    """DA-v2-like relative disparity [H, W] (unitless, >= 0, 0 on sky) from GT depth [H, W].

    Draws ``gain ~ U(8, 12)`` then ``shift ~ U(0, shift_max)`` (nothing for an all-sky image) and applies
    :func:`relative_disparity_from_draws`."""
    depth_gt = _check_depth("depth_gt", depth_gt)
    check_finite_float("blur_px", blur_px, minimum=0.0, strict=True)
    check_finite_float("shift_max", shift_max, minimum=0.0)
    inv = _blurred_inverse_depth(depth_gt, blur_px * depth_gt.shape[1] / REFERENCE_WIDTH)
    if float(inv.max()) <= 0:
        return np.zeros_like(depth_gt)
    gain = float(rng.uniform(8.0, 12.0))
    return _disparity(depth_gt, inv, gain, float(rng.uniform(0.0, shift_max)))


def relative_disparity_from_draws(depth_gt, *, gain: float, shift: float, blur_px: float = 1.0) -> np.ndarray:
    """The deterministic part of :func:`pseudo_relative_disparity`: ``gain / max(blur(1/d)) * blur(1/d)
    + 10 shift`` on surface pixels, 0 on sky (all zeros for an all-sky image)."""
    depth_gt = _check_depth("depth_gt", depth_gt)
    check_finite_float("blur_px", blur_px, minimum=0.0, strict=True)
    inv = _blurred_inverse_depth(depth_gt, blur_px * depth_gt.shape[1] / REFERENCE_WIDTH)
    if float(inv.max()) <= 0:
        return np.zeros_like(depth_gt)
    return _disparity(depth_gt, inv, float(gain), float(shift))


def _disparity(depth_gt: np.ndarray, inv: np.ndarray, gain: float, shift: float) -> np.ndarray:
    a = gain / float(inv.max())
    b = shift * 10.0
    return np.where(depth_gt > 0, a * inv + b, 0.0).astype(np.float32)


def relative_depth_from_disparity(disparity) -> np.ndarray:
    """Omni-Scene's post-processing of a DA-v2 disparity [H, W] into the PCC reference [H, W] in [0, 1]:
    ``ratio = min(max / (min + 0.001), 50)``; ``depth = 1 / max(disp, max / ratio)`` (a far clamp at
    ``ratio`` times the nearest depth); then min-max normalisation (all zeros if the result is constant)."""
    disp = np.asarray(disparity, dtype=np.float64)
    if disp.ndim != 2 or not np.isfinite(disp).all():
        raise ValueError(f"disparity: expected a finite [H, W] array, got shape {list(disp.shape)}")
    dmax, dmin = float(disp.max()), float(disp.min())
    if dmax <= 0:
        raise ValueError("disparity: expected a positive maximum (at least one surface pixel)")
    ratio = min(dmax / (dmin + 0.001), 50.0)
    depth = 1.0 / np.maximum(disp, dmax / ratio)
    lo, hi = depth.min(), depth.max()
    if hi - lo <= 0:
        return np.zeros(disp.shape, dtype=np.float32)
    return ((depth - lo) / (hi - lo)).astype(np.float32)


__all__ = ["pseudo_metric_depth", "pseudo_metric_depth_from_noise", "pseudo_relative_disparity",
           "relative_depth_from_disparity", "relative_disparity_from_draws"]
