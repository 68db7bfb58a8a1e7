"""Image and depth metrics of the Omni-Scene protocol (reference/protocols_and_baselines.md 1.8).

Images are channel-last RGB ``[B, H, W, 3]`` (like ``Views.images`` and the rasterizer's ``rgb``), in
[0, 1]; every image metric returns one value per image, ``[B]``.

- :func:`psnr`: clip to [0, 1], MSE over all pixels and channels of each image, ``-10 log10(MSE)``
  (``inf`` for identical images).
- :func:`ssim`: skimage ``structural_similarity(win_size=11, gaussian_weights=True, sigma=1.5,
  data_range=1, channel_axis=...)`` re-implemented in torch, including skimage's defaults
  ``use_sample_covariance=True`` (covariances scaled by 121/120) and the crop of the 5-pixel border
  (computed here as a "valid" separable convolution, so no padding rule is involved).
- :func:`pcc`: Pearson correlation between rendered depth and the relative-depth reference, flattened
  over all views of a sample (torchmetrics ``PearsonCorrCoef`` on the flattened batch).
- :class:`LpipsMetric`: ``lpips.LPIPS(net="vgg")`` with ``normalize=True``, built only from local weights.
"""

from __future__ import annotations

import math
import os
import warnings

import torch
import torch.nn.functional as F

from focusgs_warp.checks import check_tensor

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03
VGG16_FILENAME = "vgg16-397923af.pth"
"""torchvision's file name for VGG16 IMAGENET1K_V1 (what ``lpips`` loads), looked up in the torch hub cache."""
VGG16_ENV = "FOCUSGS_VGG16_WEIGHTS"
_VGG_SLICES = ((0, 4), (4, 9), (9, 16), (16, 23), (23, 30))  # lpips.pretrained_networks.vgg16 slices
_WARNED: set[str] = set()


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    dims: dict[str, int] = {}
    check_tensor("pred", pred, ("B", "H", "W", 3), dims=dims, dtype=(torch.float32, torch.float64))
    check_tensor("target", target, ("B", "H", "W", 3), dims=dims, dtype=(torch.float32, torch.float64))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """PSNR [dB] per image, [B], of images [B, H, W, 3] clipped to [0, 1] (peak 1)."""
    _check_pair(pred, target)
    mse = (pred.clamp(0, 1) - target.clamp(0, 1)).square().flatten(1).mean(dim=1)
    return -10.0 * torch.log10(mse)


def gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA, *, dtype=torch.float64, device=None):
    """Normalised 1D Gaussian taps, [size] (11 taps at sigma 1.5 = scipy's truncate 3.5)."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _blur_valid(x: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filter without padding, [N, 1, H, W] -> [N, 1, H - 10, W - 10]."""
    k = taps.numel()
    x = F.conv2d(x, taps.view(1, 1, k, 1))
    return F.conv2d(x, taps.view(1, 1, 1, k))


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM per image, [B], of images [B, H, W, 3] (skimage's Gaussian-weighted SSIM, data_range 1).

    Images are not clipped (like skimage); H and W must be >= 11. Differentiable.
    """
    _check_pair(pred, target)
    b, h, w, _ = pred.shape
    if h < SSIM_WINDOW or w < SSIM_WINDOW:
        raise ValueError(f"pred: SSIM needs H, W >= {SSIM_WINDOW}, got {h}x{w}")
    x = pred.permute(0, 3, 1, 2).reshape(b * 3, 1, h, w)
    y = target.permute(0, 3, 1, 2).reshape(b * 3, 1, h, w)
    taps = gaussian_window(dtype=x.dtype, device=x.device)
    mu_x, mu_y = _blur_valid(x, taps), _blur_valid(y, taps)
    cov_norm = SSIM_WINDOW**2 / (SSIM_WINDOW**2 - 1)  # skimage's use_sample_covariance=True default
    vx = cov_norm * (_blur_valid(x * x, taps) - mu_x * mu_x)
    vy = cov_norm * (_blur_valid(y * y, taps) - mu_y * mu_y)
    vxy = cov_norm * (_blur_valid(x * y, taps) - mu_x * mu_y)
    c1, c2 = SSIM_K1**2, SSIM_K2**2
    s = ((2 * mu_x * mu_y + c1) * (2 * vxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (vx + vy + c2))
    return s.reshape(b, 3, -1).mean(dim=(1, 2))


def pcc(depth: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Pearson correlation between rendered depth and the reference, over all elements, 0-d tensor.

    Args:
        depth: rendered (accumulated) camera-z depth of all target views of a sample, e.g. [V, H, W].
        reference: relative-depth reference of the same shape (protocol 1.7, in [0, 1]).

    Returns NaN when either input is constant (the correlation is undefined). Computed in float64.
    """
    check_tensor("depth", depth, dtype=(torch.float32, torch.float64))
    check_tensor("reference", reference, tuple(depth.shape), dtype=(torch.float32, torch.float64))
    if depth.numel() < 2:
        raise ValueError(f"depth: PCC needs at least 2 values, got {depth.numel()}")
    x = depth.reshape(-1).double()
    y = reference.reshape(-1).double()
    x, y = x - x.mean(), y - y.mean()
    denom = torch.sqrt((x * x).sum() * (y * y).sum())
    return torch.where(denom > 0, (x * y).sum() / denom, torch.full_like(denom, math.nan))


def find_vgg16_weights(path: str | os.PathLike | None = None) -> str | None:
    """Local VGG16 weights: ``path``, else ``$FOCUSGS_VGG16_WEIGHTS``, else the torch hub cache
    (``$TORCH_HOME/hub/checkpoints/vgg16-397923af.pth``). None when none exists; never downloads.

    Raises:
        FileNotFoundError: ``path`` (or the environment variable) names a file that does not exist.
    """
    for source, candidate in (("vgg_weights", path), (VGG16_ENV, os.environ.get(VGG16_ENV))):
        if candidate:
            if not os.path.isfile(candidate):
                raise FileNotFoundError(f"{source}: no VGG16 weights file at {os.fspath(candidate)!r}")
            return os.fspath(candidate)
    cached = os.path.join(torch.hub.get_dir(), "checkpoints", VGG16_FILENAME)
    return cached if os.path.isfile(cached) else None


def vgg16_to_lpips_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Map torchvision VGG16 keys (``features.{i}.*`` or ``{i}.*``) to lpips' ``slice{k}.{i}.*``."""
    out = {}
    for key, value in state.items():
        name = key[len("features."):] if key.startswith("features.") else key
        head, _, rest = name.partition(".")
        if not head.isdigit():
            continue  # classifier.* and anything else is not part of the LPIPS trunk
        i = int(head)
        k = next((n for n, (a, b) in enumerate(_VGG_SLICES, start=1) if a <= i < b), None)
        if k is not None:
            out[f"slice{k}.{i}.{rest}"] = value
    return out


class LpipsMetric(torch.nn.Module):
    """VGG-LPIPS (lpips package, ``normalize=True``) from local weights only.

    The lpips package ships its linear-layer weights; the VGG16 trunk comes from a local file
    (:func:`find_vgg16_weights`). When the package or the file is missing, ``available`` is False, one
    warning says why (once per reason per process) and calling the metric raises; with
    ``required=True`` construction raises instead. The network is frozen and in eval mode; gradients
    flow to the images, so it also serves as a loss.
    """

    def __init__(self, *, vgg_weights: str | os.PathLike | None = None, required: bool = False) -> None:
        super().__init__()
        self.net = None
        self.reason = ""
        try:
            self.net = self._build(vgg_weights)
        except (ImportError, FileNotFoundError) as err:
            self.reason = str(err)
            if required:
                raise RuntimeError(f"LPIPS required but unavailable: {self.reason} (give loss.vgg_weights=PATH or "
                                   f"$FOCUSGS_VGG16_WEIGHTS; to train without LPIPS say so: loss.lambda_lpips=0 "
                                   f"loss.lambda_comp_lpips=0)") from err
            if self.reason not in _WARNED:
                _WARNED.add(self.reason)
                warnings.warn(f"LPIPS unavailable, reported as such and left out of losses: {self.reason}")

    @property
    def available(self) -> bool:
        return self.net is not None

    @staticmethod
    def _build(vgg_weights):
        try:
            import lpips  # noqa: PLC0415 - optional dependency, imported lazily
        except ImportError as err:
            raise ImportError(f"the lpips package is not installed (pip install lpips): {err}") from err
        path = find_vgg16_weights(vgg_weights)
        if path is None:
            raise FileNotFoundError(
                f"no local VGG16 weights: pass vgg_weights, set {VGG16_ENV}, or place {VGG16_FILENAME} in "
                f"{os.path.join(torch.hub.get_dir(), 'checkpoints')}"
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torchvision's "pretrained is deprecated" from inside lpips
            net = lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False)  # random trunk: nothing downloaded
        state = torch.load(path, map_location="cpu", weights_only=True)
        mapped = vgg16_to_lpips_keys(state.get("state_dict", state))
        result = net.net.load_state_dict(mapped, strict=False)
        if result.missing_keys:
            raise ValueError(f"vgg_weights: {path!r} lacks VGG16 trunk keys {result.missing_keys[:6]}")
        net.eval()
        for p in net.parameters():
            p.requires_grad_(False)
        return net

    def train(self, mode: bool = True):  # the metric network always stays in eval mode (dropout off)
        super().train(mode)
        if self.net is not None:
            self.net.eval()
        return self

    def forward(self, pred: torch.Tensor, target: torch.Tensor, *, spatial: bool = False) -> torch.Tensor:
        """LPIPS per image [B] (or a per-pixel map [B, H, W] with ``spatial``) of images [B, H, W, 3] in [0, 1]."""
        if self.net is None:
            raise RuntimeError(f"LPIPS unavailable: {self.reason}")
        _check_pair(pred, target)
        if min(pred.shape[1:3]) < 16:  # VGG's relu5_3 sits behind 4 max-pools
            raise ValueError(f"pred: LPIPS (VGG) needs H, W >= 16, got {pred.shape[1]}x{pred.shape[2]}")
        x, y = pred.permute(0, 3, 1, 2), target.permute(0, 3, 1, 2)
        if not spatial:
            return self.net(x, y, normalize=True).reshape(-1)
        self.net.spatial = True
        try:
            return self.net(x, y, normalize=True)[:, 0]
        finally:
            self.net.spatial = False
