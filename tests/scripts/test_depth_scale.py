"""scripts/depth_scale.py: its camera z, edge mask and slope against direct computation."""

import torch

from focusgs_warp.geometry import look_at_viewmat


def test_camera_z_is_the_depth_along_each_views_axis(load_script):
    mod = load_script("depth_scale")
    viewmats = torch.stack([look_at_viewmat((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
                            look_at_viewmat((2.0, 0.0, 0.0), (2.0, 5.0, 0.0))]).double()
    points = torch.tensor([[[7.0, 0.5, 0.3]], [[2.3, 4.0, -1.0]]], dtype=torch.float64)  # one point per view
    torch.testing.assert_close(mod.camera_z(points, viewmats), torch.tensor([[7.0], [4.0]], dtype=torch.float64))


def test_smooth_pixels_leave_out_depth_edges_and_sky(load_script):
    mod = load_script("depth_scale")
    depth = torch.full((1, 5, 8), 10.0)
    depth[0, :, 5:] = 30.0  # an edge between columns 4 and 5
    depth[0, 0, 0] = 0.0  # a sky pixel
    keep = mod.smooth_pixels(depth, 1.05)[0]
    assert not keep[:, 4:6].any() and keep[2:, :4].all() and keep[:, 6:].all()
    # the sky pixel is out; its neighbours stay (the sky is not a depth: the pseudo depth's blur leaves it out too)
    assert not keep[0, 0] and keep[1, 1] and keep[0, 1]


def test_slope_recovers_a_known_line(load_script):
    mod = load_script("depth_scale")
    x = [0.1, -0.2, 0.05, 0.3]
    assert abs(mod.slope(x, [0.5 * v + 2.0 for v in x]) - 0.5) < 1e-12
