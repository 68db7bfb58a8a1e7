"""ambiguity_gradient / ambiguity_dilate through their launchers against the numpy twins."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from focusgs_warp.kernels import ambiguity as ka
from focusgs_warp.reference.ambiguity import dilate_reference, gradient_magnitude_reference
from focusgs_warp.runtime import wp_view


def test_gradient_clips_and_replicates_the_border(device, wdev):
    rng = np.random.default_rng(0)
    depth = rng.uniform(-5.0, 120.0, size=(2, 5, 7)).astype(np.float32)  # outside the clip range too
    t = torch.from_numpy(depth).to(device)
    mag = torch.empty_like(t)
    boundary = torch.empty(t.shape, dtype=torch.bool, device=device)
    ka.ambiguity_gradient_launch(wp_view(t), 0.0, 100.0, 30.0, wp_view(mag), wp_view(boundary))
    expect = gradient_magnitude_reference(depth, depth_range=(0.0, 100.0))
    np.testing.assert_allclose(mag.cpu().numpy(), expect, rtol=1e-5, atol=1e-4)
    assert (boundary.cpu().numpy() == (mag.cpu().numpy() >= 30.0)).all() and boundary.any() and not boundary.all()


@pytest.mark.parametrize("radius", [1, 2])
def test_dilate_is_the_square_window(device, wdev, radius):
    rng = np.random.default_rng(radius)
    mask = rng.random((2, 9, 6)) < 0.08
    mask[0, 0, 0] = True  # a corner pixel: the window is cut at the border
    t = torch.from_numpy(mask).to(device)
    out = torch.empty_like(t)
    ka.ambiguity_dilate_launch(wp_view(t), radius, wp_view(out))
    assert (out.cpu().numpy() == dilate_reference(mask, kernel_size=2 * radius + 1)).all()
