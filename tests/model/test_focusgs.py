"""Tests for focusgs_warp.model.focusgs (the assembled model and its comparison rows)."""

import dataclasses

import pytest
import torch

from focusgs_warp.configs import ROWS
from focusgs_warp.geometry import project_points
from focusgs_warp.model.focusgs import FocusGS, Reconstruction
from focusgs_warp.model.query_sources import QuerySource, sample_anchors
from focusgs_warp.presets import preset, scaled_queries

from tiny_model import tiny_config, tiny_sample


def test_paper_gaussian_counts_without_running():
    """At 6 x 224 x 400: 537,600 base; FocusGS +60k = 597,600; Omni-like 2,307,072 (about 4x more)."""
    focus = preset("focusgs").gaussian_counts(6, 224, 400)
    omni = preset("omni_like").gaussian_counts(6, 224, 400)
    base = preset("pixel_baseline").gaussian_counts(6, 224, 400)
    assert base["total"] == 537_600 and focus["total"] == 597_600 and omni["total"] == 2_307_072
    assert omni["volume"] == 1_769_472
    assert 1 - focus["total"] / omni["total"] == pytest.approx(0.741, abs=1e-3)
    assert scaled_queries(60_000, 112, 200) == 15_000


@pytest.mark.parametrize("row", ["pixel_baseline", "focusgs", "random_completion", "mask_rgb_edge", "mask_learned",
                                 "omni_like"])
def test_rows_produce_their_gaussian_counts(row):
    """Each row's forward gives the counts its config promises at a tiny size."""
    torch.manual_seed(0)
    cfg = tiny_config(row)
    recon = FocusGS(cfg).eval()(tiny_sample())
    want = cfg.gaussian_counts(6, 32, 64)
    assert recon.counts() == want
    assert torch.isfinite(recon.gaussians.means).all()


def test_queries_lie_on_lifted_segments_of_the_manifold():
    """FocusGS anchors are on rays of masked pixels, within Delta of their depth, before refinement."""
    cfg = tiny_config("focusgs", n_queries=500)
    sample = tiny_sample()
    model = FocusGS(cfg).eval()
    with torch.no_grad():
        pix_depth = sample.pseudo_depth
        recon = Reconstruction(base=model(sample).base, depth=pix_depth)
    out = sample_anchors(cfg, recon, sample, torch.Generator().manual_seed(1))
    anchors = out.positions
    assert anchors.shape == (500, 3) and not out.used_fallback
    uv, z, valid = project_points(anchors, sample.inputs.Ks, sample.inputs.viewmats)
    H, W = 32, 64
    # every anchor projects into some view onto a masked pixel, at a depth within d +- Delta of that pixel
    ok = torch.zeros(500, dtype=torch.bool)
    for v in range(6):
        x, y = uv[v, :, 0].floor().long(), uv[v, :, 1].floor().long()
        inside = valid[v] & (x >= 0) & (x < W) & (y >= 0) & (y < H)
        xi, yi = x.clamp(0, W - 1), y.clamp(0, H - 1)
        d = pix_depth[v, yi, xi]
        delta = cfg.ambiguity.kappa_rel * d + cfg.ambiguity.kappa_abs
        ok |= inside & out.mask[v, yi, xi] & ((z[v] - d).abs() <= delta + 1e-3)
    assert ok.float().mean() > 0.99


def test_gradients_reach_every_parameter_group():
    """One loss on base and completion Gaussians gives gradients to backbone, pixel and completion."""
    torch.manual_seed(0)
    model = FocusGS(tiny_config("focusgs")).train()
    recon = model(tiny_sample(), generator=torch.Generator().manual_seed(0))
    g = recon.gaussians
    loss = g.means.square().mean() + g.colors.mean() + g.opacities.mean() + g.scales.mean() + g.quats.sum()
    loss.backward()
    for name in ("backbone", "pixel", "completion"):
        grads = [p.grad for n, p in model.named_parameters() if n.startswith(name + ".") and p.requires_grad]
        assert grads and any(gr is not None and gr.abs().sum() > 0 for gr in grads), name


def test_deterministic_with_seed():
    """Same seed and sample -> identical reconstruction (eval mode seeds sampling from the key)."""
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        model = FocusGS(tiny_config("focusgs")).eval()
        with torch.no_grad():
            outs.append(model(tiny_sample()).gaussians.means)
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


def test_given_anchors_replace_the_draw():
    """forward(anchors=recon.query_anchors()) reuses them exactly, whatever the generator; bad anchors raise."""
    torch.manual_seed(3)
    model = FocusGS(tiny_config("focusgs")).eval()
    sample = tiny_sample()
    with torch.no_grad():
        ref = model(sample)
        other = model(sample, generator=torch.Generator().manual_seed(99))
        again = model(sample, generator=torch.Generator().manual_seed(99), anchors=ref.query_anchors())
    assert not torch.equal(other.anchors, ref.anchors)  # a different draw ...
    torch.testing.assert_close(again.anchors, ref.anchors, rtol=0, atol=0)  # ... unless the anchors are given
    torch.testing.assert_close(again.gaussians.means, ref.gaussians.means, rtol=0, atol=0)
    assert torch.equal(again.mask, ref.mask) and again.n_segments == ref.n_segments > 0
    with pytest.raises(TypeError, match="anchors: expected Anchors"):
        model(sample, anchors=ref.anchors)
    baseline = FocusGS(tiny_config("pixel_baseline")).eval()
    assert baseline(sample).query_anchors() is None
    with pytest.raises(ValueError, match="anchors: this model has no completion"):
        baseline(sample, anchors=ref.query_anchors())

def test_all_rows_have_presets_and_bad_configs_fail():
    """Every row builds; mismatched channels and unknown rows raise errors naming the field."""
    for row in ROWS:
        preset(row, scale="cpu")
    with pytest.raises(ValueError, match="row: expected one of"):
        preset("nope")
    cfg = preset("focusgs", scale="cpu")
    with pytest.raises(ValueError, match="pixel.in_channels"):
        dataclasses.replace(cfg, pixel=dataclasses.replace(cfg.pixel, in_channels=32))
    with pytest.raises(ValueError):
        dataclasses.replace(cfg, query_source="bogus")
    assert dataclasses.replace(cfg, query_source="oracle").query_source is QuerySource.ORACLE


@pytest.mark.parametrize("num_levels", [1, 2])
def test_pixel_level_gives_completion_the_pixel_features_at_full_resolution(num_levels):
    """``completion.pixel_level``: the first attended level is the pixel features at H x W, then the backbone's;
    G_comp's loss then reaches the pixel branch's U-Net, which it cannot without the option."""
    sample = tiny_sample()
    H, W = sample.inputs.height, sample.inputs.width
    seen = {}
    for pixel_level in (False, True):
        cfg = tiny_config("focusgs")
        att = dataclasses.replace(cfg.completion.attention, num_levels=num_levels)
        cfg = dataclasses.replace(cfg, completion=dataclasses.replace(cfg.completion, attention=att,
                                                                      pixel_level=pixel_level))
        torch.manual_seed(0)
        model = FocusGS(cfg).train()
        # forward(anchors, feature_maps, Ks, viewmats, ...): keep the feature maps it is given
        model.completion.register_forward_pre_hook(lambda _, args: seen.__setitem__(pixel_level, args[1]))
        recon = model(sample, generator=torch.Generator().manual_seed(0))
        recon.completion.colors.sum().backward()
        maps = seen[pixel_level]
        assert len(maps) == num_levels
        unet = [p.grad for n, p in model.named_parameters() if n.startswith("pixel.unet.")]
        reached = any(g is not None and g.abs().sum() > 0 for g in unet)
        assert reached is pixel_level
        if pixel_level:
            assert maps[0].shape == (sample.inputs.count, cfg.backbone.fpn_channels, H, W)
            assert model.pixel_level.weight.grad.abs().sum() > 0
        else:
            assert model.pixel_level is None and maps[0].shape[-1] < W
