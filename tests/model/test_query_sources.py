"""focusgs_warp.model.query_sources: the source table, the mask generators, and the placement rules (the clip,
the per-pixel budget, tau_g scaling, holes)."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.configs import ROWS
from focusgs_warp.geometry import project_points
from focusgs_warp.model import query_sources
from focusgs_warp.model.depth_fill import fill_depth_holes
from focusgs_warp.model.focusgs import FocusGS, Reconstruction
from focusgs_warp.model.query_sources import (MASKS, AmbiguityConfig, QuerySource, oracle_error_mask, random_mask,
                                              rgb_edge_mask)
from focusgs_warp.presets import preset

from tiny_model import tiny_config, tiny_sample


def _anchors(cfg, sample, depth, n_queries=4000, seed=0):
    cfg = dataclasses.replace(cfg, completion=dataclasses.replace(cfg.completion, n_queries=n_queries))
    model = FocusGS(cfg).eval()
    with torch.no_grad():
        recon = Reconstruction(base=model(sample).base, depth=depth)
    anchors = query_sources.sample_anchors(cfg, recon, sample, torch.Generator().manual_seed(seed))
    return anchors.positions, anchors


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
    anchors, out = _anchors(cfg, sample, depth)
    assert not out.used_fallback
    assert not bool(out.mask[:, :8].any()), "sky pixels must be left out of the query mask"
    far_end = amb.depth_range[1] * (1 + amb.kappa_rel) + amb.kappa_abs
    dist = torch.linalg.vector_norm(anchors - sample.inputs.viewmats.inverse()[:, None, :3, 3], dim=-1).min(0).values
    assert float(dist.max()) < far_end
    raw = dataclasses.replace(cfg, ambiguity=dataclasses.replace(amb, lift_clipped=False, query_weighting="length"))
    anchors_raw, _ = _anchors(raw, sample, depth)
    dist_raw = torch.linalg.vector_norm(anchors_raw - sample.inputs.viewmats.inverse()[:, None, :3, 3], dim=-1)
    assert float((dist_raw.min(0).values > 150).float().mean()) > 0.3


@pytest.mark.parametrize("draw", ["cdf", "race"])
def test_pixel_weighting_spreads_queries_per_masked_pixel(draw):
    """"pixel": near (4 m) and far (10 m) mask pixels get the same queries per pixel; "length" gives the far
    ones about (0.1*10+0.5)/(0.1*4+0.5) = 1.67 times more; with either draw."""
    sample = tiny_sample()
    depth = sample.pseudo_depth
    cfg = tiny_config("focusgs")
    cfg = dataclasses.replace(cfg, ambiguity=dataclasses.replace(cfg.ambiguity, query_draw=draw))
    ratios = {}
    for weighting in ("pixel", "length"):
        c = dataclasses.replace(cfg, ambiguity=dataclasses.replace(cfg.ambiguity, query_weighting=weighting))
        anchors, out = _anchors(c, sample, depth, n_queries=20000)
        z = _camera_z(anchors, sample)[0]  # view 0: front camera; its anchors lie in front of it
        uv, _, valid = project_points(anchors, sample.inputs.Ks[:1], sample.inputs.viewmats[:1])
        mine = valid[0] & (uv[0, :, 0] >= 0) & (uv[0, :, 0] < 64) & (uv[0, :, 1] >= 0) & (uv[0, :, 1] < 32)
        mask0 = out.mask[0]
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
    assert not bool(query_sources.manifold_mask(depth[:, :, :30], amb).any())
    assert bool(query_sources.manifold_mask(jump, amb)[:, :, 49:51].all())
    unscaled = dataclasses.replace(amb, tau_g_reference_width=None)
    assert bool(query_sources.manifold_mask(depth[:, :, :30], unscaled).any())
    with pytest.raises(ValueError, match="tau_g_reference_width"):
        AmbiguityConfig(tau_g_reference_width=0)
    with pytest.raises(ValueError, match=r"query_weighting: expected one of \['pixel', 'length'\]"):
        AmbiguityConfig(query_weighting="area")


def test_query_weightings_are_the_samplers():
    """The config's closed set of weightings is the one ``ops.sampling.sample_queries`` accepts."""
    from focusgs_warp.ops.sampling import WEIGHTINGS

    assert {w.value for w in query_sources.QueryWeighting} == set(WEIGHTINGS)


def test_query_draw_reaches_the_sampler():
    """``ambiguity.query_draw`` picks sample_queries' draw (the race by default, the CDF when asked)."""
    from focusgs_warp.ops import sampling

    sample = tiny_sample()
    race = tiny_config("focusgs")
    assert race.ambiguity.query_draw.value == "race"
    cfg = dataclasses.replace(race, ambiguity=dataclasses.replace(race.ambiguity, query_draw="cdf"))
    seen = []
    original = sampling._race

    def spy(*args, **kwargs):
        seen.append(1)
        return original(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sampling, "_race", spy)
        _anchors(cfg, sample, sample.pseudo_depth)
        assert not seen
        _anchors(race, sample, sample.pseudo_depth)  # the model's forward and sample_anchors both draw
        assert seen


def test_query_draws_are_the_samplers():
    """The config's closed set of draws is the one ``ops.sampling.sample_queries`` accepts; a bad one is named."""
    from focusgs_warp.ops.sampling import DRAWS

    assert {d.value for d in query_sources.QueryDraw} == set(DRAWS)
    with pytest.raises(ValueError, match=r"query_draw: expected one of \['cdf', 'race'\]"):
        AmbiguityConfig(query_draw="poisson")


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
    assert not bool(query_sources.manifold_mask(recon.depth, cfg.ambiguity)[:, 21:27, 51:59].any())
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
    expect = query_sources.manifold_mask(recon.depth, cfg.ambiguity) & query_sources.liftable(recon.depth, cfg.ambiguity)[1]
    assert torch.equal(recon.mask, expect)


def test_random_mask_matched_density(device):
    """random_mask keeps each view's pixel count (or the given density) and is reproducible from a seed."""
    like = torch.zeros(3, 10, 12, dtype=torch.bool)
    like[0, :2] = True
    like[2, :, :5] = True
    like = like.to(device)
    a = random_mask(like, generator=torch.Generator().manual_seed(1))
    b = random_mask(like, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.device == like.device
    assert a.flatten(1).sum(1).tolist() == like.flatten(1).sum(1).tolist()
    assert not torch.equal(a, like)
    d = random_mask(like, density=0.25, generator=torch.Generator().manual_seed(2))
    assert d.flatten(1).sum(1).tolist() == [30, 30, 30]
    with pytest.raises(ValueError, match="density"):
        random_mask(like, density=1.5)


def test_rgb_edge_mask_matches_opencv(device):
    """Edges equal cv2.Canny on the uint8 grey image, dilated by cv2.dilate with the same k."""
    img = np.zeros((2, 24, 30, 3), np.uint8)
    img[0, 6:16, 8:20] = (250, 200, 30)
    img[1, 3:9, 4:27] = (10, 240, 240)
    img[1, 12:, 10:14] = 128
    images = torch.from_numpy(img)
    for k in (1, 3, 5):
        out = rgb_edge_mask(images.to(device), kernel_size=k).cpu().numpy()
        for v in range(2):
            grey = cv2.cvtColor(img[v], cv2.COLOR_RGB2GRAY)
            expect = cv2.dilate((cv2.Canny(grey, 100, 200) > 0).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
            assert np.array_equal(out[v], expect)
        assert out.any()
    as_float = rgb_edge_mask((images.float() / 255).to(device))
    assert torch.equal(as_float, rgb_edge_mask(images.to(device)))
    assert not bool(rgb_edge_mask(torch.full((1, 8, 8, 3), 0.5, device=device)).any())


def test_oracle_error_mask_top_fraction(device):
    """The oracle keeps exactly ceil(f * H * W) pixels per view: those of largest mean abs error."""
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 8, 10, 3, generator=g)
    render = gt + torch.randn(2, 8, 10, 3, generator=g) * 0.1
    mask = oracle_error_mask(render.to(device), gt.to(device), top_fraction=0.15)
    assert mask.flatten(1).sum(1).tolist() == [12, 12]
    err = (render - gt).abs().mean(-1).flatten(1)
    for v in range(2):
        kept = err[v][mask[v].flatten().cpu()]
        dropped = err[v][~mask[v].flatten().cpu()]
        assert float(kept.min()) >= float(dropped.max())
    ties = oracle_error_mask(torch.ones(1, 2, 3, 1), torch.zeros(1, 2, 3, 1), top_fraction=0.5)
    assert ties.flatten().tolist() == [True, True, True, False, False, False]


def test_generators_bad_input():
    """Wrong shapes, dtypes and fractions of the mask generators raise naming the argument."""
    with pytest.raises(ValueError, match="images"):
        rgb_edge_mask(torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="kernel_size"):
        rgb_edge_mask(torch.zeros(1, 4, 4, 3), kernel_size=2)
    with pytest.raises(ValueError, match="top_fraction"):
        oracle_error_mask(torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, 3), top_fraction=0.0)
    with pytest.raises(ValueError, match="gt"):
        oracle_error_mask(torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, 1))


def test_every_source_has_a_mask_and_sampling_leaves_the_reconstruction_alone():
    """MASKS covers every QuerySource; sample_anchors returns Anchors and does not touch the Reconstruction."""
    assert set(MASKS) == set(QuerySource)
    cfg = tiny_config("focusgs", n_queries=300)
    sample = tiny_sample()
    with torch.no_grad():
        base = FocusGS(cfg).eval()(sample).base
    for source in (QuerySource.MANIFOLD, QuerySource.RANDOM_VOLUME, QuerySource.ORACLE):
        recon = Reconstruction(base=base, depth=sample.pseudo_depth)
        out = query_sources.sample_anchors(dataclasses.replace(cfg, query_source=source), recon, sample,
                                           torch.Generator().manual_seed(0))
        assert out.positions.shape == (300, 3) and out.mask.shape == sample.pseudo_depth.shape, source
        assert recon.mask is None and recon.n_segments == 0 and not recon.used_fallback, source
