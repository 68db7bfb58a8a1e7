"""ambiguity_mask / dilate_mask against OpenCV and the numpy twin, properties and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.ops.ambiguity import ambiguity_mask, dilate_mask
from focusgs_warp.reference.ambiguity import ambiguity_mask_reference, dilate_reference, gradient_magnitude_reference


def synthetic_depth(v: int, h: int, w: int, *, seed: int = 0) -> torch.Tensor:
    """Ramps plus rectangles at other depths (sharp discontinuities), quantised to 1/8 m so the float32
    gradients are exact; a few values lie outside [0, 100] to exercise the clip."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:h, 0:w]
    out = np.empty((v, h, w))
    for i in range(v):
        z = 30.0 + rng.uniform(-0.5, 0.5) * xs + rng.uniform(-0.5, 0.5) * ys
        for _ in range(4):
            y0, x0 = rng.integers(0, h - 2), rng.integers(0, w - 2)
            y1, x1 = y0 + rng.integers(2, h // 2 + 3), x0 + rng.integers(2, w // 2 + 3)
            z[y0:y1, x0:x1] = rng.uniform(-5.0, 130.0)
        z += rng.normal(0.0, 0.3, size=z.shape)
        out[i] = np.round(z * 8.0) / 8.0
    return torch.from_numpy(out).float()


def opencv_gradient(z: np.ndarray) -> np.ndarray:
    """E of one image with cv2.filter2D (a cross-correlation) and a replicated border."""
    kx = np.array([[-1.0, 0.0, 1.0]], dtype=np.float32)
    gx = cv2.filter2D(z, cv2.CV_32F, kx, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.filter2D(z, cv2.CV_32F, kx.T.copy(), borderType=cv2.BORDER_REPLICATE)
    return np.sqrt(gx.astype(np.float64) ** 2 + gy.astype(np.float64) ** 2)


def test_gradient_matches_opencv_and_numpy(device):
    """E equals cv2.filter2D (BORDER_REPLICATE) and the numpy twin on clipped synthetic depth."""
    depth = synthetic_depth(3, 29, 41)
    out = ambiguity_mask(depth.to(device))
    clipped = np.clip(depth.numpy(), 0.0, 100.0)
    for v in range(3):
        np.testing.assert_allclose(out.grad_mag[v].cpu().numpy(), opencv_gradient(clipped[v]), rtol=1e-6, atol=1e-5)
    ref = gradient_magnitude_reference(depth.numpy())
    np.testing.assert_allclose(out.grad_mag.cpu().numpy(), ref, rtol=1e-6, atol=1e-5)
    assert torch.equal(out.boundary.cpu(), torch.from_numpy(ref >= 3.0))


@pytest.mark.parametrize("kernel_size", [1, 3, 5, 7])
def test_dilation_matches_opencv(device, kernel_size):
    """dilate_mask equals cv2.dilate with a k x k square of ones (default border) and the numpy twin."""
    mask = torch.rand(2, 23, 19) < 0.04
    mask[0, 0, 0] = mask[1, -1, -1] = True
    out = dilate_mask(mask.to(device), kernel_size=kernel_size).cpu().numpy()
    element = np.ones((kernel_size, kernel_size), np.uint8)
    for v in range(2):
        expect = cv2.dilate(mask[v].numpy().astype(np.uint8), element) > 0
        assert np.array_equal(out[v], expect)
    assert np.array_equal(out, dilate_reference(mask.numpy(), kernel_size=kernel_size))


@pytest.mark.parametrize("tau_g,kernel_size,depth_range", [(3.0, 3, (0.0, 100.0)), (1.5, 5, (10.0, 60.0))])
def test_mask_matches_reference(device, tau_g, kernel_size, depth_range):
    """The whole op equals the numpy twin for several thresholds, kernel sizes and clip ranges."""
    depth = synthetic_depth(2, 33, 27, seed=3)
    out = ambiguity_mask(depth.to(device), tau_g=tau_g, kernel_size=kernel_size, depth_range=depth_range)
    mask, boundary, e = ambiguity_mask_reference(depth.numpy(), tau_g=tau_g, kernel_size=kernel_size,
                                                 depth_range=depth_range)
    assert np.array_equal(out.mask.cpu().numpy(), mask)
    assert np.array_equal(out.boundary.cpu().numpy(), boundary)
    np.testing.assert_allclose(out.grad_mag.cpu().numpy(), e, rtol=1e-6, atol=1e-5)
    assert 0 < mask.sum() < mask.size


def test_properties_identity_growth_inclusion(device):
    """k = 1 is the boundary itself, masks are nested in k, and boundary pixels are always in the mask."""
    depth = synthetic_depth(2, 30, 30, seed=5).to(device)
    masks = [ambiguity_mask(depth, kernel_size=k) for k in (1, 3, 5, 9)]
    assert torch.equal(masks[0].mask, masks[0].boundary)
    for small, big in zip(masks, masks[1:]):
        assert bool((big.mask | ~small.mask).all())
        assert int(big.mask.sum()) > int(small.mask.sum())
    for m in masks:
        assert bool((m.mask | ~m.boundary).all())


def test_independent_of_view_batching(device):
    """Each view's result is the same alone as in a batch (and for a non-contiguous input)."""
    depth = synthetic_depth(4, 21, 26, seed=7).to(device)
    batched = ambiguity_mask(depth, kernel_size=5)
    for v in range(4):
        single = ambiguity_mask(depth[v:v + 1], kernel_size=5)
        assert torch.equal(single.mask[0], batched.mask[v])
        assert torch.equal(single.grad_mag[0], batched.grad_mag[v])
    strided = depth.transpose(1, 2).contiguous().transpose(1, 2)  # same values, non-contiguous
    assert torch.equal(ambiguity_mask(strided, kernel_size=5).mask, batched.mask)


def test_border_rule_and_clip(device):
    """Replicated border: a ramp of slope s gives 2s inside and s on the edge columns; clipped values are flat."""
    ramp = (torch.arange(8, dtype=torch.float32) * 2.0).repeat(1, 5, 1)
    e = ambiguity_mask(ramp.to(device), tau_g=0.0).grad_mag.cpu()
    assert torch.equal(e[0, :, 1:-1], torch.full((5, 6), 4.0))
    assert torch.equal(e[0, :, 0], torch.full((5,), 2.0)) and torch.equal(e[0, :, -1], torch.full((5,), 2.0))
    far = torch.full((1, 6, 6), 150.0)
    far[0, :, 3:] = 400.0
    out = ambiguity_mask(far.to(device))
    assert not bool(out.boundary.any()) and float(out.grad_mag.abs().max()) == 0.0


def test_all_flat_and_empty(device):
    """Constant depth gives an empty mask; an all-True mask stays all-True under dilation."""
    out = ambiguity_mask(torch.full((2, 7, 9), 12.0, device=device), kernel_size=7)
    assert not bool(out.mask.any())
    full = torch.ones(1, 4, 5, dtype=torch.bool, device=device)
    assert bool(dilate_mask(full, kernel_size=3).all())


@pytest.mark.parametrize(
    "kwargs,depth,error,match",
    [
        ({}, torch.zeros(5, 5), ValueError, "depth"),
        ({}, torch.zeros(1, 5, 5, dtype=torch.float64), TypeError, "depth"),
        ({"kernel_size": 4}, None, ValueError, "kernel_size"),
        ({"kernel_size": 0}, None, ValueError, "kernel_size"),
        ({"kernel_size": 3.0}, None, TypeError, "kernel_size"),
        ({"tau_g": -1.0}, None, ValueError, "tau_g"),
        ({"tau_g": float("nan")}, None, ValueError, "tau_g"),
        ({"depth_range": (10.0, 5.0)}, None, ValueError, "depth_range"),
        ({"depth_range": 5.0}, None, TypeError, "depth_range"),
    ],
)
def test_bad_input(kwargs, depth, error, match):
    """Wrong shapes/dtypes, even or non-int k, negative or NaN tau and bad ranges raise naming the argument."""
    depth = torch.ones(1, 5, 5) if depth is None else depth
    with pytest.raises(error, match=match):
        ambiguity_mask(depth, **kwargs)


def test_nan_depth_rejected(device):
    """NaN depth is an error, not silently thresholded."""
    depth = torch.ones(1, 4, 4, device=device)
    depth[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="depth"):
        ambiguity_mask(depth)
    with pytest.raises(TypeError, match="mask"):
        dilate_mask(torch.ones(1, 4, 4, device=device), kernel_size=3)
