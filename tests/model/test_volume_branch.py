"""Tests for focusgs_warp.model.volume_branch (Omni-Scene-like triplane volume branch)."""

import pytest
import torch

from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.model.volume_branch import (
    PLANES,
    VolumeBranch,
    VolumeBranchConfig,
    fuse_pixel_features,
    plane_query_points,
    plane_uv,
    volume_gaussian_count,
)

IMAGE = (30, 40)


def _cams(device, dtype=torch.float32):
    eyes = [(0.5, 0.0, 0.5), (0.0, 0.5, 0.0), (-0.3, -0.3, 1.0)]
    targets = [(4.0, 0.0, 0.0), (0.0, 4.0, 0.0), (-3.0, -3.0, 0.0)]
    vm = torch.stack([look_at_viewmat(e, t, dtype=dtype) for e, t in zip(eyes, targets)]).to(device)
    Ks = torch.tensor([[30.0, 0, 20.0], [0, 28.0, 15.0], [0, 0, 1]], dtype=dtype).repeat(3, 1, 1).to(device)
    return Ks, vm


def _inputs(device, cfg, dtype=torch.float32):
    Ks, vm = _cams(device, dtype)
    maps = [torch.randn(3, cfg.channels, 8, 10, device=device, dtype=dtype)]
    # Pixel-Gaussian centres over a box a little larger than the tiny pc_range, so some fall outside.
    pm = (torch.rand(200, 3, dtype=dtype) * torch.tensor([10.0, 10.0, 4.0], dtype=dtype)
          - torch.tensor([5.0, 5.0, 1.5], dtype=dtype)).to(device)
    pf = torch.randn(200, cfg.pixel_feature_channels, device=device, dtype=dtype)
    return maps, Ks, vm, pm, pf


def test_count_formula_at_full_size_without_running():
    """192 x 192 x 16 x 3 = 1,769,472 Gaussians and Omni-Scene's voxel size, from the config alone."""
    cfg = VolumeBranchConfig()
    assert volume_gaussian_count(cfg) == cfg.num_gaussians == 1_769_472
    assert cfg.num_voxels == 589_824
    assert cfg.voxel_size == pytest.approx((100 / 192, 100 / 192, 0.9375))
    assert volume_gaussian_count(VolumeBranchConfig(gaussians_per_voxel=1, grid=(10, 20, 3))) == 600


def test_tiny_forward_shapes_and_bounds(device):
    """Tiny config: N = H W Z g valid Gaussians, means within centre +- 2 voxel sizes, planes shaped per axis."""
    cfg = VolumeBranchConfig.for_tests()
    m = VolumeBranch(cfg).to(device)
    with torch.no_grad():  # push tanh / sigmoid towards saturation so the bounds are exercised
        m.decoder.head.bias.normal_(0.0, 4.0)
    maps, Ks, vm, pm, pf = _inputs(device, cfg)
    out = m(maps, Ks, vm, image_size=IMAGE, pixel_means=pm, pixel_features=pf)
    g = out.gaussians
    assert g.count == 8 * 8 * 4 * 3 == cfg.num_gaussians
    assert [tuple(p.shape) for p in out.planes] == [(8, 8, 16), (4, 8, 16), (8, 4, 16)]
    vs2 = 2 * torch.tensor(cfg.voxel_size, device=device)
    # Independent voxel centres in (h, w, z, gaussian) order.
    h, w, z = torch.meshgrid(torch.arange(8), torch.arange(8), torch.arange(4), indexing="ij")
    centres = torch.stack([-4 + (w + 0.5) * 1.0, -4 + (h + 0.5) * 1.0, -1 + (z + 0.5) * 0.75], -1).reshape(-1, 3)
    centres = centres.to(device).repeat_interleave(3, 0)
    d = (g.means - centres).abs()
    assert (d <= vs2 + 1e-6).all() and (d > 0.5 * vs2).any()
    assert ((g.scales > 0) & (g.scales <= vs2 + 1e-6)).all()
    assert ((g.opacities > 0) & (g.opacities < 1)).all() and ((g.colors > 0) & (g.colors < 1)).all()
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(g.count, device=device))


def test_plane_queries_project_onto_their_own_cells():
    """Each plane query's pillar anchors land on its own cell centre in its plane's [rows, cols] map."""
    grid = (5, 3, 2)
    shapes = {"hw": (5, 3), "zh": (2, 5), "wz": (3, 2)}
    for plane in PLANES:
        rows, cols = shapes[plane]
        pts = plane_query_points(grid, plane, 4)
        r, c = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
        want = torch.stack([(c + 0.5) / cols, (r + 0.5) / rows], -1).reshape(-1, 1, 2).expand(-1, 4, 2)
        torch.testing.assert_close(plane_uv(pts, plane), want)
        assert pts.shape == (rows * cols, 4, 3)


def test_fusion_matches_loop_scatter_mean():
    """Plane scatter-means equal a loop over points; points outside pc_range are dropped."""
    cfg = VolumeBranchConfig.for_tests()
    pm = torch.rand(60, 3) * torch.tensor([10.0, 10.0, 4.0]) - torch.tensor([5.0, 5.0, 1.5])
    pf = torch.randn(60, 8)
    got = fuse_pixel_features(cfg, pm, pf)
    want = [torch.zeros(8, 8, 8), torch.zeros(8, 4, 8), torch.zeros(8, 8, 4)]
    count = [torch.zeros(8, 8), torch.zeros(4, 8), torch.zeros(8, 4)]
    for p, f in zip(pm.tolist(), pf):
        x, y, zz = p
        if not (-4 <= x < 4 and -4 <= y < 4 and -1 <= zz < 2):
            continue
        w, h, z = int(x + 4), int(y + 4), int((zz + 1) / 0.75)
        for k, (a, b) in enumerate([(h, w), (z, h), (w, z)]):
            want[k][:, a, b] += f
            count[k][a, b] += 1
    for k in range(3):
        torch.testing.assert_close(got[k], want[k] / count[k].clamp(min=1))


def test_decoder_chunking_and_checkpoint_do_not_change_results():
    """Different chunk sizes and checkpointing give the same Gaussians and gradients."""
    results = []
    for chunk, ckpt in ((1, False), (1 << 20, False), (70, True)):
        torch.manual_seed(3)
        cfg = VolumeBranchConfig.for_tests(decoder_chunk=chunk, decoder_checkpoint=ckpt)
        m = VolumeBranch(cfg)
        torch.manual_seed(4)
        maps, Ks, vm, pm, pf = _inputs("cpu", cfg)
        g = m(maps, Ks, vm, image_size=IMAGE).gaussians
        (g.means.sum() + g.colors.sum()).backward()
        results.append((g.means.detach(), m.decoder.mlp[0].weight.grad.clone()))
    for means, grad in results[1:]:
        torch.testing.assert_close(means, results[0][0])
        torch.testing.assert_close(grad, results[0][1])


def test_gradients_reach_every_parameter():
    """A loss on every output field sends a nonzero gradient to every parameter tensor."""
    cfg = VolumeBranchConfig.for_tests()
    m = VolumeBranch(cfg)
    with torch.no_grad():  # zero-initialised attention weights block the camera-encoder gradient at init
        for layer in m.layers:
            if layer.cross is not None:
                for agg in layer.cross.aggregations:
                    agg.weights_fc.weight.normal_(0, 0.1)
    maps, Ks, vm, pm, pf = _inputs("cpu", cfg)
    g = m(maps, Ks, vm, image_size=IMAGE, pixel_means=pm, pixel_features=pf).gaussians
    (g.means.sum() + g.scales.sum() + g.quats.sum() + g.opacities.sum() + g.colors.sum()).backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("n_cross", [0, 1])
def test_images_matter_only_with_cross_attention(n_cross):
    """The output depends on the image features exactly when some layer cross-attends to them."""
    m = VolumeBranch(VolumeBranchConfig.for_tests(n_cross_layers=n_cross)).eval()
    maps, Ks, vm, _, _ = _inputs("cpu", m.config)
    a = m(maps, Ks, vm, image_size=IMAGE).gaussians.means
    b = m([maps[0] + torch.randn_like(maps[0])], Ks, vm, image_size=IMAGE).gaussians.means
    assert torch.allclose(a, b) == (n_cross == 0)


@pytest.mark.parametrize(
    "kwargs,field",
    [({"grid": (8, 8)}, "grid"), ({"pc_range": (0, 0, 0, -1, 1, 1)}, "pc_range"), ({"num_heads": 3}, "num_heads"),
     ({"pos_dims": (6, 6, 6)}, "pos_dims"), ({"image_points": (3, 4, 4)}, r"image_points\[0\]"),
     ({"n_cross_layers": 3}, "n_cross_layers"), ({"dropout": 1.5}, "dropout"),
     ({"gaussians_per_voxel": 0}, "gaussians_per_voxel")],
)
def test_bad_config_names_field(kwargs, field):
    """Invalid config values raise an error naming the field."""
    with pytest.raises((ValueError, TypeError), match=field):
        VolumeBranchConfig.for_tests(**kwargs)


def test_bad_inputs_name_argument():
    """Half the pixel inputs, wrong shapes or a fusion-less config raise errors naming the argument."""
    cfg = VolumeBranchConfig.for_tests()
    m = VolumeBranch(cfg)
    maps, Ks, vm, pm, pf = _inputs("cpu", cfg)
    with pytest.raises(ValueError, match="pixel_means"):
        m(maps, Ks, vm, image_size=IMAGE, pixel_means=pm)
    with pytest.raises(ValueError, match="pixel_features"):
        m(maps, Ks, vm, image_size=IMAGE, pixel_means=pm, pixel_features=pf[:, :4])
    with pytest.raises(ValueError, match="feature_maps"):
        m([maps[0][:, :8]], Ks, vm, image_size=IMAGE)
    with pytest.raises(ValueError, match="pixel_features"):
        no_fusion = VolumeBranch(VolumeBranchConfig.for_tests(pixel_feature_channels=None))
        no_fusion(maps, Ks, vm, image_size=IMAGE, pixel_means=pm, pixel_features=pf)
