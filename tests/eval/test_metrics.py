"""Tests of focusgs_warp.eval.metrics against independent numpy/scipy references."""

from __future__ import annotations

import math
import sys
import warnings

import numpy as np
import pytest
import torch

from focusgs_warp.eval import metrics
from focusgs_warp.eval.metrics import LpipsMetric, find_vgg16_weights, pcc, psnr, ssim, vgg16_to_lpips_keys


def _ssim_reference(a: np.ndarray, b: np.ndarray) -> float:
    """skimage's structural_similarity(win_size=11, gaussian_weights=True, sigma=1.5, data_range=1,
    use_sample_covariance=True) of one HxWx3 pair, written from its definition with scipy.ndimage."""
    from scipy.ndimage import gaussian_filter

    filt = lambda z: gaussian_filter(z, sigma=1.5, truncate=3.5, mode="reflect")  # noqa: E731
    c1, c2, norm, pad = 0.01**2, 0.03**2, 121 / 120, 5
    vals = []
    for c in range(3):
        x, y = a[..., c].astype(np.float64), b[..., c].astype(np.float64)
        ux, uy = filt(x), filt(y)
        vx = norm * (filt(x * x) - ux * ux)
        vy = norm * (filt(y * y) - uy * uy)
        vxy = norm * (filt(x * y) - ux * uy)
        s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux**2 + uy**2 + c1) * (vx + vy + c2))
        vals.append(s[pad:-pad, pad:-pad].mean())
    return float(np.mean(vals))


def _pair(b=2, h=24, w=30, dtype=torch.float64, device="cpu"):
    gen = torch.Generator().manual_seed(3)
    target = torch.rand(b, h, w, 3, generator=gen, dtype=dtype)
    pred = (0.7 * target + 0.3 * torch.rand(b, h, w, 3, generator=gen, dtype=dtype)).clamp(0, 1)
    return pred.to(device), target.to(device)


def test_psnr_of_known_mse(device):
    """A constant error of 0.1 gives MSE 0.01 and PSNR 20 dB, per image."""
    target = torch.full((2, 8, 9, 3), 0.5, device=device)
    pred = target.clone()
    pred[0] += 0.1
    pred[1] += 0.01
    torch.testing.assert_close(psnr(pred, target), torch.tensor([20.0, 40.0], device=device), atol=1e-3, rtol=0)


def test_psnr_clips_to_unit_range():
    """Values outside [0, 1] are clipped first (Omni-Scene), so 1.5 vs 1.0 is a perfect match."""
    out = psnr(torch.full((1, 4, 4, 3), 1.5), torch.ones(1, 4, 4, 3))
    assert math.isinf(float(out[0]))
    ref = -10 * math.log10(0.25)
    torch.testing.assert_close(psnr(torch.full((1, 4, 4, 3), -1.0), torch.full((1, 4, 4, 3), 0.5)),
                               torch.tensor([ref]))


def test_ssim_matches_scipy_reference(device):
    """SSIM equals the scipy-filter reference in float64 (tight) and float32."""
    pred, target = _pair(device=device)
    ref = torch.tensor([_ssim_reference(p.cpu().numpy(), t.cpu().numpy()) for p, t in zip(pred, target)],
                       dtype=torch.float64, device=device)
    torch.testing.assert_close(ssim(pred, target), ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(ssim(pred.float(), target.float()).double(), ref, atol=2e-5, rtol=0)


def test_ssim_matches_skimage_if_installed():
    """SSIM equals skimage.metrics.structural_similarity with the protocol's arguments."""
    skm = pytest.importorskip("skimage.metrics")
    pred, target = _pair(b=1)
    ref = skm.structural_similarity(target[0].numpy(), pred[0].numpy(), win_size=11, gaussian_weights=True,
                                    channel_axis=2, data_range=1.0)
    assert abs(float(ssim(pred, target)[0]) - ref) < 1e-10


def test_ssim_identity_and_small_images():
    """SSIM of an image with itself is 1; images smaller than the window are rejected."""
    pred, _ = _pair()
    torch.testing.assert_close(ssim(pred, pred), torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="11"):
        ssim(torch.rand(1, 10, 20, 3), torch.rand(1, 10, 20, 3))


def test_ssim_is_differentiable():
    """SSIM has gradients with respect to the prediction (usable as a loss)."""
    pred, target = _pair(b=1, dtype=torch.float32)
    pred.requires_grad_(True)
    ssim(pred, target).sum().backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) > 0


def test_image_metric_inputs_validated():
    """Channel-first images and mismatching shapes raise errors naming the argument."""
    with pytest.raises(ValueError, match="pred"):
        psnr(torch.rand(1, 3, 16, 16), torch.rand(1, 16, 16, 3))
    with pytest.raises(ValueError, match="target"):
        ssim(torch.rand(1, 16, 16, 3), torch.rand(1, 16, 17, 3))


def test_pcc_matches_numpy_corrcoef(device):
    """PCC over all views of a sample equals numpy.corrcoef of the flattened arrays."""
    gen = torch.Generator().manual_seed(5)
    ref = torch.rand(18, 6, 10, generator=gen)
    depth = 30 * ref + 5 * torch.rand(18, 6, 10, generator=gen)
    expected = np.corrcoef(depth.numpy().ravel(), ref.numpy().ravel())[0, 1]
    got = pcc(depth.to(device), ref.to(device))
    assert got.dim() == 0 and abs(float(got) - expected) < 1e-10
    assert abs(float(pcc(-depth, ref)) + expected) < 1e-10


def test_pcc_constant_and_bad_shapes():
    """A constant input gives NaN (undefined); mismatching shapes are named."""
    assert math.isnan(float(pcc(torch.zeros(2, 4, 4), torch.rand(2, 4, 4))))
    with pytest.raises(ValueError, match="reference"):
        pcc(torch.rand(2, 4, 4), torch.rand(2, 4, 5))


def test_vgg16_key_mapping():
    """torchvision VGG16 keys map onto lpips' slice layout; classifier keys are dropped."""
    state = {"features.0.weight": torch.zeros(1), "features.5.bias": torch.zeros(1), "28.weight": torch.zeros(1),
             "features.16.weight": torch.zeros(1), "classifier.0.weight": torch.zeros(1)}
    assert sorted(vgg16_to_lpips_keys(state)) == ["slice1.0.weight", "slice2.5.bias", "slice4.16.weight",
                                                  "slice5.28.weight"]


def test_find_vgg16_weights_sources(tmp_path, monkeypatch):
    """Argument, then environment variable, then the torch hub cache; None when nothing is local."""
    monkeypatch.delenv(metrics.VGG16_ENV, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    assert find_vgg16_weights() is None
    cached = tmp_path / "torch" / "hub" / "checkpoints" / metrics.VGG16_FILENAME
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"x")
    assert find_vgg16_weights() == str(cached)
    other = tmp_path / "vgg.pth"
    other.write_bytes(b"x")
    monkeypatch.setenv(metrics.VGG16_ENV, str(other))
    assert find_vgg16_weights() == str(other)
    assert find_vgg16_weights(cached) == str(cached)
    with pytest.raises(FileNotFoundError, match="vgg_weights"):
        find_vgg16_weights(tmp_path / "missing.pth")
    monkeypatch.setenv(metrics.VGG16_ENV, str(tmp_path / "missing.pth"))
    with pytest.raises(FileNotFoundError, match=metrics.VGG16_ENV):
        find_vgg16_weights()


def test_lpips_unavailable_warns_once_and_required_raises(monkeypatch):
    """Without the lpips package: one warning, available=False, calls raise; required=True raises."""
    monkeypatch.setitem(sys.modules, "lpips", None)  # makes `import lpips` fail even where it is installed
    monkeypatch.setattr(metrics, "_WARNED", set())
    with pytest.warns(UserWarning, match="lpips package is not installed"):
        metric = LpipsMetric()
    assert not metric.available
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not LpipsMetric().available  # same reason: no second warning
    with pytest.raises(RuntimeError, match="unavailable"):
        metric(torch.rand(1, 16, 16, 3), torch.rand(1, 16, 16, 3))
    with pytest.raises(RuntimeError, match="lpips"):
        LpipsMetric(required=True)


def test_lpips_without_vgg_weights(tmp_path, monkeypatch):
    """With lpips installed but no local VGG16 file: unavailable, and the message says where to put it."""
    pytest.importorskip("lpips")
    monkeypatch.delenv(metrics.VGG16_ENV, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(RuntimeError, match=metrics.VGG16_FILENAME):
        LpipsMetric(required=True)


def test_lpips_with_local_fake_vgg(tmp_path):
    """With lpips installed and a local (random) VGG16 file: weights loaded, LPIPS(x, x) = 0, grads flow."""
    pytest.importorskip("lpips")
    import torchvision

    torch.manual_seed(0)
    features = torchvision.models.vgg.make_layers(torchvision.models.vgg.cfgs["D"])  # VGG16 trunk, random
    path = tmp_path / "vgg16.pth"
    torch.save({f"features.{k}": v for k, v in features.state_dict().items()}, path)
    metric = LpipsMetric(vgg_weights=path, required=True)
    torch.testing.assert_close(metric.net.net.slice3.get_submodule("14").weight, features[14].weight)
    x, y = torch.rand(2, 32, 48, 3), torch.rand(2, 32, 48, 3, requires_grad=True)
    torch.testing.assert_close(metric(x, x), torch.zeros(2), atol=1e-6, rtol=0)
    value = metric(x, y)
    assert value.shape == (2,) and bool((value > 0).all())
    assert metric(x, y, spatial=True).shape == (2, 32, 48)
    value.sum().backward()
    assert y.grad is not None and not any(p.requires_grad for p in metric.parameters())
