"""Torch twin of :mod:`focusgs_warp.data.pseudo_depth`, batched over views and on any device.

Same model, same constants (the module docstring of ``pseudo_depth`` describes it): a Metric3D-like
metric depth + confidence (:func:`pseudo_metric_depth`) and a DA-v2-like relative disparity
(:func:`pseudo_relative_disparity`), then Omni-Scene's post-processing into the PCC reference
(:func:`relative_depth_from_disparity`). Each seeded function draws its random numbers from a
``torch.Generator`` on the tensors' device and calls a deterministic core (``*_from_noise`` /
``*_from_draws``) that, given the same draws, matches the numpy core to float tolerance. Differences from
the numpy path, by design:

- the random numbers come from torch, not numpy, so the seeded outputs are not those of ``focusgs data
  build`` (same distribution, different draws);
- the elliptical holes are rasterised analytically (pixel ``(x, y)`` inside the rotated ellipse) instead of
  by ``cv2.ellipse``'s polygon fill: the same ellipses up to their boundary pixels.

Gaussian blurs follow ``cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)`` on float32
images: kernel size ``round(8 sigma + 1) | 1``, taps ``exp(-x^2 / (2 sigma^2))`` normalised, separable,
the border mirrored with the edge pixel repeated (``fedcba|abcdef|fedcba``); computed as two matrix
products (:func:`blur_matrix`).

Shapes: depth maps ``[V, H, W]`` float32 in metres (0 = no surface); per-view draws ``[V]``.
"""

from __future__ import annotations

import functools
import math

import torch

from focusgs_warp.checks import check_finite_float
from focusgs_warp.data.pseudo_depth import REFERENCE_WIDTH

MAX_HOLES = 5  # the numpy model draws 2-5 ellipses per image
# cv2.ellipse's filled polygon also covers the pixels its outline passes through, about 0.4 px beyond the
# ellipse: with this margin on the half axes the areas match (mean area ratio 0.99 over 200 random ellipses).
CV2_FILL_MARGIN_PX = 0.4


def _check_depth(name: str, depth) -> torch.Tensor:
    if not isinstance(depth, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(depth).__name__}")
    if depth.ndim != 3:
        raise ValueError(f"{name}: expected shape [V, H, W], got {list(depth.shape)}")
    if not depth.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {depth.dtype}")
    return depth.float()


def _check_like(name: str, value, depth: torch.Tensor, shape) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    if tuple(value.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(value.shape)}")
    if value.device != depth.device:
        raise ValueError(f"{name}: expected device {depth.device}, got {value.device}")
    return value


def gaussian_kernel1d(sigma: float, *, device=None) -> torch.Tensor:
    """cv2's Gaussian taps for ``ksize = (0, 0)`` on float32 images, float32 [K] (computed in float64)."""
    check_finite_float("sigma", sigma, minimum=0.0, strict=True)
    size = int(round(sigma * 8 + 1)) | 1
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    taps = torch.exp(-(x * x) / (2 * sigma * sigma))
    return (taps / taps.sum()).float().to(device)


def reflect_indices(n: int, pad: int, *, device=None) -> torch.Tensor:
    """Source index of each of the ``n + 2 pad`` padded positions under BORDER_REFLECT (edge repeated),
    folding as often as needed when ``pad > n``; int64 [n + 2 pad]."""
    p = torch.arange(-pad, n + pad, device=device) % (2 * n)
    return torch.where(p >= n, 2 * n - 1 - p, p)


@functools.lru_cache(maxsize=32)
def blur_matrix(n: int, sigma: float, device: str = "cpu") -> torch.Tensor:
    """The 1-D blur along an axis of length ``n`` as a matrix, float32 [n, n]: ``out = A @ x`` applies the
    cv2 taps with BORDER_REFLECT (the folded-back taps summed into their source columns)."""
    taps = gaussian_kernel1d(sigma).double()
    k = taps.numel()
    pad = (k - 1) // 2
    cols = reflect_indices(n, pad)[torch.arange(n)[:, None] + torch.arange(k)[None]]  # [n, K] source pixels
    out = torch.zeros((n, n), dtype=torch.float64).scatter_add_(1, cols, taps.expand(n, k).contiguous())
    return out.float().to(device)


def gaussian_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """``cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)`` of each image [V, H, W].

    Two matrix products (``A_h X A_w^T``, :func:`blur_matrix`) rather than a convolution: exact float32
    on CUDA too (cuDNN convolutions default to TF32; float32 matmuls do not) and deterministic."""
    if images.ndim != 3:
        raise ValueError(f"images: expected shape [V, H, W], got {list(images.shape)}")
    _, h, w = images.shape
    dev = str(images.device)
    return blur_matrix(h, float(sigma), dev) @ images.float() @ blur_matrix(w, float(sigma), dev).T


def blurred_inverse_depth(depth: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """Gaussian blur of 1/depth over surface pixels (sky excluded by normalised convolution), [V, H, W]."""
    surface = depth > 0
    inv = torch.where(surface, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
    both = gaussian_blur(torch.cat([inv, surface.float()]), sigma_px)
    num, den = both[: len(depth)], both[len(depth):]
    return torch.where(den > 1e-3, num / den.clamp_min(1e-3), torch.zeros_like(num))


def _standardised_blur(white: torch.Tensor, sigma_px: float) -> torch.Tensor:
    field = gaussian_blur(white, sigma_px)
    mean = field.mean(dim=(1, 2), keepdim=True)
    std = field.std(dim=(1, 2), unbiased=False, keepdim=True)
    return (field - mean) / std.clamp_min(1e-6)


def pseudo_metric_depth_from_noise(depth_gt: torch.Tensor, *, scale: torch.Tensor, field_noise: torch.Tensor,
                                   pixel_noise: torch.Tensor, holes: torch.Tensor, field_sigma: float = 0.04,
                                   blur_px: float = 1.5, noise_sigma: float = 0.02,
                                   sky_depth: float = 200.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Twin of ``pseudo_depth.pseudo_metric_depth_from_noise`` for V views.

    Args:
        depth_gt: GT camera-z depth [V, H, W], m (0 = sky).
        scale: per-view scale factor [V]. field_noise, pixel_noise: white noise [V, H, W].
        holes: bool [V, H, W], True where the prediction is dropped.

    Returns:
        (depth [V, H, W] in m, 0 in holes; confidence [V, H, W] in [0, 1]), float32.
    """
    depth_gt = _check_depth("depth_gt", depth_gt)
    v, h, w = depth_gt.shape
    for name, value in (("field_sigma", field_sigma), ("noise_sigma", noise_sigma)):
        check_finite_float(name, value, minimum=0.0)
    check_finite_float("blur_px", blur_px, minimum=0.0, strict=True)
    check_finite_float("sky_depth", sky_depth, minimum=0.0, strict=True)
    scale = _check_like("scale", scale, depth_gt, (v,)).float().view(v, 1, 1)
    field_noise = _check_like("field_noise", field_noise, depth_gt, (v, h, w)).float()
    pixel_noise = _check_like("pixel_noise", pixel_noise, depth_gt, (v, h, w)).float()
    holes = _check_like("holes", holes, depth_gt, (v, h, w)).bool()
    px = w / REFERENCE_WIDTH
    field = torch.exp(field_sigma * _standardised_blur(field_noise, 25.0 * px))
    inv = blurred_inverse_depth(depth_gt, blur_px * px)
    surface = depth_gt > 0
    blurred = torch.where(inv > 0, 1.0 / inv.clamp_min(1e-6), torch.zeros_like(inv))
    noise = 1.0 + noise_sigma * pixel_noise
    sky = torch.full_like(depth_gt, sky_depth)
    pred = torch.where(surface, blurred * scale * field * noise, sky).clamp_min(0.0)
    gy, gx = torch.gradient(torch.log(torch.where(surface, depth_gt, sky)), dim=(1, 2))
    edge = torch.sqrt(gx * gx + gy * gy) / px
    conf = 0.95 * torch.exp(-edge / 0.15) * torch.exp(-torch.where(surface, pred, torch.zeros_like(pred)) / 120.0)
    conf = torch.where(surface, conf, torch.full_like(conf, 0.05))
    pred = pred.masked_fill(holes, 0.0)
    conf = conf.masked_fill(holes, 0.0)
    return pred, conf.clamp(0.0, 1.0)


def ellipse_mask(height: int, width: int, *, centres: torch.Tensor, axes: torch.Tensor, angles_deg: torch.Tensor,
                 active: torch.Tensor) -> torch.Tensor:
    """Filled ellipses like ``cv2.ellipse(mask, centre, axes, angle, 0, 360, 1, -1)`` (integer pixel
    coordinates, angle clockwise in the image), analytically: bool [V, H, W]. The half axes are grown by
    ``CV2_FILL_MARGIN_PX`` to match cv2's filled area.

    Args:
        centres: (x, y) pixels [V, E, 2]; axes: half axes (a, b) pixels [V, E, 2]; angles_deg: [V, E];
        active: bool [V, E], which ellipses to draw.
    """
    dev = centres.device
    y = torch.arange(height, device=dev, dtype=torch.float32).view(1, 1, -1, 1)
    x = torch.arange(width, device=dev, dtype=torch.float32).view(1, 1, 1, -1)
    dx = x - centres[..., 0, None, None].float()
    dy = y - centres[..., 1, None, None].float()
    t = torch.deg2rad(angles_deg.float())[..., None, None]
    lx = dx * torch.cos(t) + dy * torch.sin(t)
    ly = -dx * torch.sin(t) + dy * torch.cos(t)
    a = axes[..., 0, None, None].float() + CV2_FILL_MARGIN_PX
    b = axes[..., 1, None, None].float() + CV2_FILL_MARGIN_PX
    inside = (lx / a) ** 2 + (ly / b) ** 2 <= 1.0
    return (inside & active[..., None, None]).any(dim=1)


def random_holes(views: int, height: int, width: int, fraction: float, *, generator: torch.Generator) -> torch.Tensor:
    """The numpy model's holes: 2-5 ellipses per image of aspect U(0.5, 2) and equal area, about ``fraction``
    of the image in all, at uniform integer centres and angles; bool [V, H, W] on the generator's device."""
    dev = generator.device
    count = torch.randint(2, MAX_HOLES + 1, (views, 1), generator=generator, device=dev)
    aspect = torch.rand((views, MAX_HOLES), generator=generator, device=dev) * 1.5 + 0.5
    area = fraction * height * width / count
    a = torch.floor(torch.sqrt(area * aspect / math.pi)).clamp_min(1)
    b = torch.floor(torch.sqrt(area / aspect / math.pi)).clamp_min(1)
    cx = torch.randint(0, width, (views, MAX_HOLES), generator=generator, device=dev)
    cy = torch.randint(0, height, (views, MAX_HOLES), generator=generator, device=dev)
    angle = torch.rand((views, MAX_HOLES), generator=generator, device=dev) * 180.0
    active = torch.arange(MAX_HOLES, device=dev)[None] < count
    return ellipse_mask(height, width, centres=torch.stack([cx, cy], -1), axes=torch.stack([a, b], -1),
                        angles_deg=angle, active=active)


def pseudo_metric_depth(depth_gt: torch.Tensor, *, generator: torch.Generator, scale_sigma: float = 0.08,
                        field_sigma: float = 0.04, blur_px: float = 1.5, noise_sigma: float = 0.02,
                        hole_fraction: float = 0.02, sky_depth: float = 200.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Seeded Metric3D-like depth and confidence of V views (twin of ``pseudo_depth.pseudo_metric_depth``).

    Args:
        depth_gt: GT depth [V, H, W], m. generator: a ``torch.Generator`` on ``depth_gt``'s device.
    Returns:
        (depth [V, H, W] m, confidence [V, H, W] in [0, 1]), float32.
    """
    depth_gt = _check_depth("depth_gt", depth_gt)
    _check_generator(generator, depth_gt)
    check_finite_float("scale_sigma", scale_sigma, minimum=0.0)
    check_finite_float("hole_fraction", hole_fraction, minimum=0.0)
    v, h, w = depth_gt.shape
    dev = depth_gt.device
    scale = torch.exp(torch.randn((v,), generator=generator, device=dev) * scale_sigma)
    field_noise = torch.randn((v, h, w), generator=generator, device=dev)
    pixel_noise = torch.randn((v, h, w), generator=generator, device=dev)
    if hole_fraction > 0:
        holes = random_holes(v, h, w, hole_fraction, generator=generator)
    else:
        holes = torch.zeros((v, h, w), dtype=torch.bool, device=dev)
    return pseudo_metric_depth_from_noise(depth_gt, scale=scale, field_noise=field_noise, pixel_noise=pixel_noise,
                                          holes=holes, field_sigma=field_sigma, blur_px=blur_px,
                                          noise_sigma=noise_sigma, sky_depth=sky_depth)


def relative_disparity_from_draws(depth_gt: torch.Tensor, *, gain: torch.Tensor, shift: torch.Tensor,
                                  blur_px: float = 1.0) -> torch.Tensor:
    """Twin of ``pseudo_depth.relative_disparity_from_draws`` for V views: ``gain [V] / max(blur(1/d)) *
    blur(1/d) + 10 shift [V]`` on surfaces, 0 on sky; all-sky views are all zeros. float32 [V, H, W]."""
    depth_gt = _check_depth("depth_gt", depth_gt)
    check_finite_float("blur_px", blur_px, minimum=0.0, strict=True)
    v = depth_gt.shape[0]
    gain = _check_like("gain", gain, depth_gt, (v,)).float().view(v, 1, 1)
    shift = _check_like("shift", shift, depth_gt, (v,)).float().view(v, 1, 1)
    inv = blurred_inverse_depth(depth_gt, blur_px * depth_gt.shape[2] / REFERENCE_WIDTH)
    peak = inv.amax(dim=(1, 2), keepdim=True)
    disp = torch.where(depth_gt > 0, gain / peak.clamp_min(1e-30) * inv + shift * 10.0, torch.zeros_like(inv))
    return torch.where(peak > 0, disp, torch.zeros_like(disp))


def pseudo_relative_disparity(depth_gt: torch.Tensor, *, generator: torch.Generator, blur_px: float = 1.0,
                              shift_max: float = 0.05) -> torch.Tensor:
    """Seeded DA-v2-like relative disparity of V views, float32 [V, H, W] (twin of
    ``pseudo_depth.pseudo_relative_disparity``: gain ~ U(8, 12), shift ~ U(0, shift_max) per view)."""
    depth_gt = _check_depth("depth_gt", depth_gt)
    _check_generator(generator, depth_gt)
    check_finite_float("shift_max", shift_max, minimum=0.0)
    v, dev = depth_gt.shape[0], depth_gt.device
    gain = torch.rand((v,), generator=generator, device=dev) * 4.0 + 8.0
    shift = torch.rand((v,), generator=generator, device=dev) * shift_max
    return relative_disparity_from_draws(depth_gt, gain=gain, shift=shift, blur_px=blur_px)


def relative_depth_from_disparity(disparity: torch.Tensor) -> torch.Tensor:
    """Twin of ``pseudo_depth.relative_depth_from_disparity`` per view (float64 inside), float32 [V, H, W].

    Raises ValueError when a view has no positive disparity (this check synchronises with the device)."""
    disp = _check_depth("disparity", disparity).double()
    dmax = disp.amax(dim=(1, 2), keepdim=True)
    dmin = disp.amin(dim=(1, 2), keepdim=True)
    bad = ~torch.isfinite(disp).all() | (dmax <= 0).any()
    if bool(bad):
        raise ValueError("disparity: expected finite values and a positive maximum in every view "
                         "(at least one surface pixel)")
    ratio = (dmax / (dmin + 0.001)).clamp_max(50.0)
    depth = 1.0 / torch.maximum(disp, dmax / ratio)
    lo = depth.amin(dim=(1, 2), keepdim=True)
    hi = depth.amax(dim=(1, 2), keepdim=True)
    span = hi - lo
    out = torch.where(span > 0, (depth - lo) / torch.where(span > 0, span, torch.ones_like(span)),
                      torch.zeros_like(depth))
    return out.float()


def _check_generator(generator, depth: torch.Tensor) -> None:
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator, got {type(generator).__name__}")
    if torch.device(generator.device).type != depth.device.type:
        raise ValueError(f"generator: expected one on {depth.device}, got one on {generator.device}")


__all__ = ["blur_matrix", "blurred_inverse_depth", "ellipse_mask", "gaussian_blur", "gaussian_kernel1d",
           "pseudo_metric_depth",
           "pseudo_metric_depth_from_noise", "pseudo_relative_disparity", "random_holes", "reflect_indices",
           "relative_depth_from_disparity", "relative_disparity_from_draws"]
