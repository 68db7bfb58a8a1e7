"""A small synthetic ViewerScene shared by the viewer tests: a grey ground plane of G_base splats in
front of a six-camera rig, a bright red cluster of G_comp splats on it, segments and queries."""

import math

import torch

from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.io.usd_cameras import Cameras
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.viewer.scene import Part, ViewerScene

YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
RED = (0.95, 0.05, 0.05)


def rig_cameras(height=32, width=64) -> Cameras:
    """Six surround cameras at 1.5 m, the first looking along +y (forward in the LiDAR frame)."""
    targets = [(-math.sin(math.radians(y)) * 10, math.cos(math.radians(y)) * 10, 1.5) for y in YAWS]
    vms = torch.stack([look_at_viewmat((0.0, 0.0, 1.5), t) for t in targets])
    K = torch.tensor([[0.8 * width, 0.0, width / 2], [0.0, 0.8 * width, height / 2], [0.0, 0.0, 1.0]]).repeat(6, 1, 1)
    return Cameras(Ks=K, viewmats=vms, width=width, height=height, names=[f"CAM_{i}" for i in range(6)])


def blob(centre, n, spread, color, scale, seed) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    means = torch.tensor(centre) + spread * (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.0, 1.0, 0.2])
    return Gaussians(means=means, quats=torch.tensor([1.0, 0, 0, 0]).repeat(n, 1), scales=torch.full((n, 3), scale),
                     opacities=torch.full((n,), 0.9), colors=torch.tensor(color).repeat(n, 1))


def synthetic_scene(*, with_volume=False) -> ViewerScene:
    cams = rig_cameras()
    base = blob((0.0, 10.0, 0.0), 3000, 16.0, (0.55, 0.55, 0.6), 0.25, 0)
    comp = blob((0.0, 8.0, 1.0), 1200, 7.0, RED, 0.3, 1)
    parts = {Part.BASE: base, Part.COMPLETION: comp}
    if with_volume:
        parts[Part.VOLUME] = blob((5.0, 5.0, 2.0), 100, 2.0, (0.1, 0.8, 0.1), 0.3, 2)
    images = torch.rand(6, cams.height, cams.width, 3, generator=torch.Generator().manual_seed(3))
    p0 = comp.means[:50] - torch.tensor([0.0, 1.0, 0.0])
    segments = torch.stack([p0, comp.means[:50] + torch.tensor([0.0, 1.0, 0.0])], dim=1)
    return ViewerScene(parts=parts, cameras=cams, images=images, segments=segments, queries=comp.means[:80].clone(),
                       title="synthetic")
