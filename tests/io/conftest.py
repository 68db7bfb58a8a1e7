"""Fixtures for the io tests: small random Gaussians and OpenCV cameras (fx != fy, off-centre)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.model.gaussians import Gaussians


def random_gaussians(n: int, seed: int = 0, device="cpu") -> Gaussians:
    """``n`` valid Gaussians (unit quaternions, scales 1-21 cm, opacities in (0.01, 0.99))."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return Gaussians(
        means=torch.randn(n, 3, generator=g) * 5.0,
        quats=q / q.norm(dim=1, keepdim=True),
        scales=torch.rand(n, 3, generator=g) * 0.2 + 0.01,
        opacities=torch.rand(n, generator=g) * 0.98 + 0.01,
        colors=torch.rand(n, 3, generator=g),
    ).to(device)


def random_cameras(v: int = 2):
    """``v`` 640 x 400 cameras with fx != fy, an off-centre principal point and rotated poses."""
    from focusgs_warp.io.usd_cameras import Cameras

    Ks = torch.tensor([[700.0, 0.0, 250.0], [0.0, 520.0, 190.0], [0.0, 0.0, 1.0]]).repeat(v, 1, 1)
    viewmats = []
    for i in range(v):
        R = torch.tensor(cv2.Rodrigues(np.array([0.2, 0.3 + 0.7 * i, -0.4]))[0], dtype=torch.float32)
        m = torch.eye(4)
        m[:3, :3], m[:3, 3] = R, torch.tensor([0.5, -1.0 + i, 2.0])
        viewmats.append(m)
    return Cameras(Ks=Ks, viewmats=torch.stack(viewmats), width=640, height=400,
                   names=[f"CAM_{i}@0" for i in range(v)], near=0.1, far=500.0)


@pytest.fixture
def make_gaussians():
    """The ``random_gaussians(n, seed=0, device="cpu")`` factory."""
    return random_gaussians


@pytest.fixture
def make_cameras():
    """The ``random_cameras(v=2)`` factory."""
    return random_cameras
