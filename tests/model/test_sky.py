"""Tests for focusgs_warp.model.sky (the predicted sky behind G_final renders) and its use by the model."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from focusgs_warp.data.sample import Views
from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.model.decoder import render
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.sky import Sky, SkyConfig, SkyHead, ray_directions, sh_basis
from focusgs_warp.train.losses import FocusGSLoss, LossConfig
from focusgs_warp.train.objective import Objective

from tiny_model import tiny_config, tiny_sample


def _fibonacci_sphere(n: int) -> torch.Tensor:
    """n near-uniform unit directions (the golden-angle spiral), float64."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return torch.from_numpy(np.stack([r * np.cos(phi), r * np.sin(phi), z], -1))


def test_sh_basis_is_orthonormal_on_the_sphere():
    """The Gram matrix of the 9 functions over the sphere (area 4 pi) is the identity: an error in one constant or
    one polynomial breaks it."""
    d = _fibonacci_sphere(200_000)
    y = sh_basis(d, 2)
    gram = (y.T @ y) * (4 * math.pi / d.shape[0])
    assert torch.allclose(gram, torch.eye(9, dtype=gram.dtype), atol=2e-4)
    assert sh_basis(d[:5], 0).shape == (5, 1) and sh_basis(d[:5], 1).shape == (5, 4)
    with pytest.raises(ValueError, match="degree"):
        sh_basis(d[:5], 3)


def test_ray_directions_match_back_projected_pixels():
    """Each direction is the unit vector from the camera centre to the pixel centre lifted to depth 1 (computed
    here from the inverse of the full 4x4 projection, not the module's K^-1 / R path)."""
    H, W = 6, 10
    K = torch.tensor([[7.0, 0.0, 4.5], [0.0, 6.0, 3.2], [0.0, 0.0, 1.0]])
    vm = look_at_viewmat((1.0, -2.0, 1.5), (4.0, 6.0, 2.5))
    d = ray_directions(K[None], vm[None], H, W)[0]
    P = np.eye(4)
    P[:3, :3] = K.double().numpy()
    inv = np.linalg.inv(P @ vm.double().numpy())
    centre = np.linalg.inv(vm.double().numpy())[:3, 3]
    for y, x in ((0, 0), (5, 9), (2, 7)):
        world = inv @ np.array([x + 0.5, y + 0.5, 1.0, 1.0])
        ref = world[:3] / world[3] - centre
        ref /= np.linalg.norm(ref)
        np.testing.assert_allclose(d[y, x].numpy(), ref, atol=1e-6)


def _views(n=2, H=12, W=16):
    K = torch.tensor([[14.0, 0.0, W / 2], [0.0, 14.0, H / 2], [0.0, 0.0, 1.0]]).repeat(n, 1, 1)
    vms = torch.stack([look_at_viewmat((0.0, 0.0, 1.5), (math.cos(a) * 10, math.sin(a) * 10, 1.5))
                       for a in np.linspace(0, 2, n)])
    return Views(images=torch.zeros(n, H, W, 3), Ks=K, viewmats=vms)


def _gaussians(n=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 2 + torch.tensor([8.0, 2.0, 1.5])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    return Gaussians(means, quats, torch.rand(n, 3, generator=g) * 0.4 + 0.1, torch.rand(n, generator=g) * 0.8,
                     torch.rand(n, 3, generator=g))


def test_a_uniform_sky_renders_like_the_rasterizers_background():
    """A degree-0 sky is one colour: the render over it equals the rasterizer's own background path."""
    views, g = _views(), _gaussians()
    coeffs = torch.tensor([[0.8, -0.3, 1.7]])
    sky = Sky(coeffs=coeffs, degree=0)
    colour = torch.sigmoid(coeffs[0] * 0.28209479177387814)
    a = render(g, views, sky=sky)
    b = render(g, views, background=colour)
    assert torch.allclose(a.rgb, b.rgb, atol=1e-6)
    assert torch.equal(a.alpha, b.alpha)
    assert 0.05 < float(a.alpha.mean()) < 0.95  # both the Gaussians and the sky show
    with pytest.raises(ValueError, match="background, sky"):
        render(g, views, sky=sky, background=colour)


def test_sky_colour_follows_the_direction():
    """A sky with only the Y10 (z) term is brighter above the horizon than below, equal on it."""
    coeffs = torch.zeros(4, 3)
    coeffs[2] = 3.0
    sky = Sky(coeffs=coeffs, degree=1)
    c = sky.colour(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
    assert c[0, 0] > 0.8 and c[2, 0] < 0.2
    assert torch.allclose(c[1], torch.full((3,), 0.5))


def test_head_starts_grey_and_learns_from_the_uncovered_pixels():
    """An untrained head gives 0.5 everywhere; the loss of a render over it reaches the head's weights."""
    head = SkyHead(8, SkyConfig())
    sky = head(torch.randn(6, 8, 4, 5))
    views = _views()
    assert torch.allclose(sky.at(views), torch.full((2, 12, 16, 3), 0.5))
    out = render(_gaussians(), views, sky=sky)
    (out.rgb - 1.0).abs().mean().backward()
    assert head.mlp[-1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="sh_degree"):
        SkyConfig(sh_degree=3)
    with pytest.raises(ValueError, match="hidden"):
        SkyConfig(hidden=0)


def test_detached_features_keep_the_sky_gradient_out_of_the_backbone():
    """``detach_features``: the sky's loss trains the head's weights but sends nothing into its input features;
    without it the features get gradient (the head's first layer is random, the last zero: a few steps of SGD
    on the last layer make it non-zero first)."""
    for detach in (False, True):
        torch.manual_seed(0)
        head = SkyHead(8, SkyConfig(detach_features=detach))
        with torch.no_grad():
            head.mlp[-1].weight.normal_()
        feats = torch.randn(6, 8, 4, 5, requires_grad=True)
        (head(feats).at(_views()) - 1.0).abs().mean().backward()
        assert head.mlp[0].weight.grad.abs().sum() > 0
        assert (feats.grad is None) == detach, detach
    with pytest.raises(ValueError, match="detach_features"):
        SkyConfig(detach_features="yes")


def test_model_with_a_sky_trains_it_and_renders_over_it():
    """``model.sky`` adds the head (and only then: old checkpoints have no sky keys); the training loss reaches
    it, and the model's render is the Gaussians over the sky."""
    sample = tiny_sample()
    base_cfg = tiny_config("depth_init")
    plain = FocusGS(base_cfg)
    assert plain.sky is None and not any(k.startswith("sky.") for k in plain.state_dict())
    model = FocusGS(dataclasses.replace(base_cfg, sky=SkyConfig(sh_degree=1)))
    recon = model(sample)
    assert recon.sky is not None and recon.sky.coeffs.shape == (4, 3)
    loss = Objective(FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0))).terms(model, recon, sample)["total"]
    loss.backward()
    assert model.sky.mlp[-1].weight.grad.abs().sum() > 0
    with torch.no_grad():
        out = recon.render(sample.targets)
        bare = render(recon.gaussians, sample.targets)
        sky = recon.sky.at(sample.targets)
    assert torch.allclose(out.rgb, bare.rgb + (1 - bare.alpha)[..., None] * sky, atol=1e-6)


def test_eval_scores_the_render_over_the_sky():
    """``focusgs eval`` scores what a user sees: with a sky whose colour differs from black, its PSNR is the one of
    the Gaussians over that sky, not over black."""
    from focusgs_warp.eval import metrics
    from focusgs_warp.eval.evaluate import evaluate_sample

    sample = tiny_sample()
    model = FocusGS(dataclasses.replace(tiny_config("depth_init"), sky=SkyConfig(sh_degree=0))).eval()
    with torch.no_grad():
        model.sky.mlp[-1].bias.fill_(2.0)  # a bright uniform sky
        recon = model(sample)
        over_sky = recon.render(sample.targets).rgb.clamp(0, 1)
        over_black = render(recon.gaussians, sample.targets).rgb.clamp(0, 1)
        row = evaluate_sample(model, sample, score_mask=False)
    gt = sample.targets.images
    assert row["all"]["psnr"] == pytest.approx(float(metrics.psnr(over_sky, gt).mean()), abs=1e-4)
    assert abs(float(metrics.psnr(over_black, gt).mean()) - row["all"]["psnr"]) > 0.05
