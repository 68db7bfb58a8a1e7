"""Query placement rules of focusgs_warp.model.queries: the clip, the per-pixel budget, tau_g scaling, holes."""

import dataclasses

import pytest
import torch

from focusgs_warp.geometry import project_points
from focusgs_warp.model import queries
from focusgs_warp.model.depth_fill import fill_depth_holes
from focusgs_warp.model.focusgs import AmbiguityConfig, FocusGS, Reconstruction
from focusgs_warp.model.presets import ROWS, preset

from tiny_model import tiny_config, tiny_sample


def _anchors(cfg, sample, depth, n_queries=4000, seed=0):
    cfg = dataclasses.replace(cfg, completion=dataclasses.replace(cfg.completion, n_queries=n_queries))
    model = FocusGS(cfg).eval()
    with torch.no_grad():
        recon = Reconstruction(base=model(sample).base, depth=depth)
    anchors = queries.sample_anchors(cfg, recon, sample, torch.Generator().manual_seed(seed))
    return anchors, recon


def _sky_sample():
    """The tiny sample with a sky band (200 m, as the pseudo depth gives sky) over the top rows."""
    sample = tiny_sample()
    depth = sample.pseudo_depth.clone()
    depth[:, :8] = 200.0
    return dataclasses.replace(sample, pseudo_depth=depth), depth


def _camera_z(anchors, sample):
    _, z, _ = project_points(anchors, sample.inputs.Ks, sample.inputs.viewmats)
    return z


def test_no_query_lands_beyond_the_clip_depth():
    """With the clip rule no anchor is farther than the clip (+ its segment half-length) in any view it came
    from; without it, the sky's 200 m segments take a large share of the budget."""
    sample, depth = _sky_sample()
    cfg = tiny_config("focusgs")
    amb = cfg.ambiguity
    anchors, recon = _anchors(cfg, sample, depth)
    assert not recon.used_fallback
    assert not bool(recon.mask[:, :8].any()), "sky pixels must be left out of the query mask"
    far_end = amb.depth_range[1] * (1 + amb.kappa_rel) + amb.kappa_abs
    dist = torch.linalg.vector_norm(anchors - sample.inputs.viewmats.inverse()[:, None, :3, 3], dim=-1).min(0).values
    assert float(dist.max()) < far_end
    raw = dataclasses.replace(cfg, ambiguity=dataclasses.replace(amb, lift_clipped=False, query_weighting="length"))
    anchors_raw, _ = _anchors(raw, sample, depth)
    dist_raw = torch.linalg.vector_norm(anchors_raw - sample.inputs.viewmats.inverse()[:, None, :3, 3], dim=-1)
    assert float((dist_raw.min(0).values > 150).float().mean()) > 0.3


def test_pixel_weighting_spreads_queries_per_masked_pixel():
    """"pixel": near (4 m) and far (10 m) mask pixels get the same queries per pixel; "length" gives the far
    ones about (0.1*10+0.5)/(0.1*4+0.5) = 1.67 times more."""
    sample = tiny_sample()
    depth = sample.pseudo_depth
    cfg = tiny_config("focusgs")
    ratios = {}
    for weighting in ("pixel", "length"):
        c = dataclasses.replace(cfg, ambiguity=dataclasses.replace(cfg.ambiguity, query_weighting=weighting))
        anchors, recon = _anchors(c, sample, depth, n_queries=20000)
        z = _camera_z(anchors, sample)[0]  # view 0: front camera; its anchors lie in front of it
        uv, _, valid = project_points(anchors, sample.inputs.Ks[:1], sample.inputs.viewmats[:1])
        mine = valid[0] & (uv[0, :, 0] >= 0) & (uv[0, :, 0] < 64) & (uv[0, :, 1] >= 0) & (uv[0, :, 1] < 32)
        mask0 = recon.mask[0]
        near_px = int((mask0 & (depth[0] < 5)).sum())
        far_px = int((mask0 & (depth[0] > 5)).sum())
        near_q = int((mine & (z < 7)).sum())
        far_q = int((mine & (z >= 7)).sum())
        ratios[weighting] = (far_q / far_px) / (near_q / near_px)
    assert ratios["pixel"] == pytest.approx(1.0, abs=0.15)
    assert ratios["length"] == pytest.approx(1.5 / 0.9, rel=0.15)


def test_tau_g_scales_with_the_pixel_footprint():
    """At 100 px width tau_g = 3 m counts as 12 m: a ground-like slope of 5 m per pixel step is no edge,
    a 20 m jump still is; without the reference width the slope is marked."""
    amb = AmbiguityConfig()
    assert amb.threshold(400) == 3.0 and amb.threshold(100) == 12.0 and amb.threshold(800) == 1.5
    depth = torch.arange(100, dtype=torch.float32).repeat(1, 10, 1) * 2.5  # 2.5 m per column: E = 5
    depth = depth.clamp(max=90.0)
    depth[:, :, 10:] += 0.0
    jump = torch.full((1, 10, 100), 10.0)
    jump[:, :, 50:] = 30.0
    assert not bool(queries.manifold_mask(depth[:, :, :30], amb).any())
    assert bool(queries.manifold_mask(jump, amb)[:, :, 49:51].all())
    unscaled = dataclasses.replace(amb, tau_g_reference_width=None)
    assert bool(queries.manifold_mask(depth[:, :, :30], unscaled).any())
    with pytest.raises(ValueError, match="tau_g_reference_width"):
        AmbiguityConfig(tau_g_reference_width=0)
    with pytest.raises(ValueError, match="query_weighting"):
        AmbiguityConfig(query_weighting="area")


def test_fill_depth_holes_keeps_valid_pixels_and_fills_from_the_neighbourhood():
    """Valid pixels are unchanged; a hole inside a constant region takes that value; a hole on a two-level
    boundary takes a value between the two levels; a view with no valid pixel is unchanged."""
    depth = torch.full((3, 16, 24), 8.0)
    depth[1, :, 12:] = 20.0
    depth[0, 4:9, 5:11] = 0.0  # hole inside the 8 m region
    depth[1, 5:11, 9:15] = 0.0  # hole across the 8 / 20 m boundary
    depth[2] = 0.0
    filled = fill_depth_holes(depth)
    valid = depth > 0
    assert torch.equal(filled[valid], depth[valid])
    assert torch.allclose(filled[0, 4:9, 5:11], torch.tensor(8.0))
    hole = filled[1, 5:11, 9:15]
    assert bool(((hole >= 8.0) & (hole <= 20.0)).all()) and hole.min() < 12 and hole.max() > 16
    assert torch.equal(filled[2], depth[2])


def test_pseudo_depth_holes_no_longer_put_gaussians_on_the_camera():
    """With a hole in the pseudo depth the base Gaussians there sit near the surrounding depth, not at 0 m
    (fill_depth_holes=True, the default), and the hole makes no fake edge in the query mask."""
    sample = tiny_sample()
    depth = sample.pseudo_depth.clone()
    depth[:, 20:28, 50:60] = 0.0
    sample = dataclasses.replace(sample, pseudo_depth=depth)
    cfg = tiny_config("depth_init")
    torch.manual_seed(0)
    with torch.no_grad():
        recon = FocusGS(cfg).eval()(sample)
    hole = recon.depth[:, 20:28, 50:60]
    assert float(hole.min()) > 10.0 * 0.8  # the residual moves depth by at most exp(+-0.2)
    assert not bool(queries.manifold_mask(recon.depth, cfg.ambiguity)[:, 21:27, 51:59].any())
    raw = dataclasses.replace(cfg, pixel=dataclasses.replace(cfg.pixel, fill_depth_holes=False))
    torch.manual_seed(0)
    with torch.no_grad():
        recon_raw = FocusGS(raw).eval()(sample)
    assert float(recon_raw.depth[:, 20:28, 50:60].max()) == 0.0


def test_depth_init_rows_predict_a_residual_and_the_mask_follows_the_predicted_depth():
    """Rows (b)-(d) (all depth-init rows) predict a bounded depth residual; the query mask is the manifold
    of the predicted (not the pseudo) depth."""
    for row in ROWS:
        pix = preset(row, scale="cpu").pixel
        assert pix.depth_residual == pix.use_depth_init, row
    sample = tiny_sample()
    cfg = tiny_config("focusgs")
    torch.manual_seed(0)
    model = FocusGS(cfg).eval()
    with torch.no_grad():
        model.pixel.head[-1].bias[-1] = 3.0  # tanh(3) ~ 1: depth ~ pseudo * exp(0.2) everywhere
        recon = model(sample)
    assert not torch.allclose(recon.depth, sample.pseudo_depth)
    expect = queries.manifold_mask(recon.depth, cfg.ambiguity) & queries.liftable(recon.depth, cfg.ambiguity)[1]
    assert torch.equal(recon.mask, expect)
