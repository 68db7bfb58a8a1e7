"""scripts/hole_reach.py: point-to-segment distances, window depth ranges and input visibility, against loops."""

import math

import numpy as np
import torch

from focusgs_warp.data.sample import Views
from focusgs_warp.geometry import look_at_viewmat


def test_point_segment_distance_matches_dense_sampling_of_the_segments(load_script):
    mod = load_script("hole_reach")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(700, 3, generator=g) * 3  # more than one chunk
    p0, p1 = torch.randn(9, 3, generator=g) * 2, torch.randn(9, 3, generator=g) * 2
    got = mod.point_segment_distance(x, p0, p1)
    t = torch.linspace(0, 1, 4001, dtype=torch.float64)
    pts = (p0.double()[:, None] + t[None, :, None] * (p1 - p0).double()[:, None]).reshape(-1, 3)
    want = torch.cdist(x.double(), pts).amin(1)
    assert torch.all(got <= want + 1e-6)  # exact minimum is at most the sampled one
    assert torch.allclose(got, want, atol=2e-3)
    assert torch.isinf(mod.point_segment_distance(x[:3], p0[:0], p1[:0])).all()


def test_input_visibility_classes(load_script):
    """One camera at the origin looking along +y at a wall 10 m away: a point on the wall is visible, one behind
    it occluded, one in front free space, one behind the camera outside; a sky pixel counts as free space."""
    mod = load_script("hole_reach")
    H, W = 8, 8
    K = torch.tensor([[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]])[None]
    vm = look_at_viewmat((0.0, 0.0, 0.0), (0.0, 10.0, 0.0))[None]
    depths = torch.full((1, H, W), 10.0)
    depths[0, 0, :] = 0.0  # the top row sees sky
    views = Views(images=torch.zeros(1, H, W, 3), Ks=K, viewmats=vm, depths=depths)
    top = math.tan(math.atan(3.5 / 8.0))  # the direction through the centre of pixel row 0 (z up in the world)
    pts = torch.tensor([[0.0, 10.0, 0.0], [0.0, 14.0, 0.0], [0.0, 6.0, 0.0], [0.0, -5.0, 0.0], [0.0, 10.0, 10 * top]])
    got = mod.input_visibility(pts, views).tolist()
    assert got == [0, 1, 2, 3, 2]
    assert [mod.VISIBILITY[c] for c in got[:4]] == ["visible", "occluded", "free_space", "outside"]
    assert np.isclose(top, 0.4375)


def test_input_visibility_takes_the_best_class_over_the_views(load_script):
    """Three cameras looking along +y: A at the origin sees a wall at 10 m, B at the origin one at 5 m, C is 30 m to
    the side. A point on A's wall (behind B's, outside C) is visible; one behind both walls (outside C) is
    occluded; one behind all three cameras is outside."""
    mod = load_script("hole_reach")
    H, W = 8, 8
    K = torch.tensor([[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]]).repeat(3, 1, 1)
    vm = torch.stack([look_at_viewmat((0.0, 0.0, 0.0), (0.0, 10.0, 0.0)), look_at_viewmat((0.0, 0.0, 0.0), (0.0, 10.0, 0.0)),
                      look_at_viewmat((30.0, 0.0, 0.0), (30.0, 10.0, 0.0))])
    depths = torch.stack([torch.full((H, W), 10.0), torch.full((H, W), 5.0), torch.full((H, W), 10.0)])
    views = Views(images=torch.zeros(3, H, W, 3), Ks=K, viewmats=vm, depths=depths)
    pts = torch.tensor([[0.0, 10.0, 0.0], [0.0, 14.0, 0.0], [0.0, -5.0, 0.0]])
    assert mod.input_visibility(pts, views).tolist() == [0, 1, 3]
