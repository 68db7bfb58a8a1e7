"""evaluate_sample / evaluate: the query-mask diagnostics against the oracle error mask, input-view scores and
the ambiguity-region scores."""

import dataclasses

import numpy as np
import pytest
import torch

from focusgs_warp.eval.evaluate import evaluate, evaluate_sample
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.reference.rasterize import rasterize as rasterize_reference

from tiny_model import tiny_config, tiny_sample


def _numpy_oracle(render: np.ndarray, gt: np.ndarray, fraction: float) -> np.ndarray:
    """Top ceil(fraction H W) mean-abs-error pixels per view, ties to the lower flat index (numpy, independent)."""
    v, h, w, _ = render.shape
    err = np.abs(render - gt).mean(-1).reshape(v, -1)
    keep = int(np.ceil(fraction * h * w))
    out = np.zeros_like(err, dtype=bool)
    for i in range(v):
        order = np.lexsort((np.arange(h * w), -err[i]))  # by error descending, then index ascending
        out[i, order[:keep]] = True
    return out.reshape(v, h, w)


def _numpy_manifold(depth: np.ndarray, amb) -> np.ndarray:
    """The query rule's region of a depth map, recounted (ops/ambiguity.py's equations): central differences
    without the 1/2 of the clipped depth with replicated borders, E >= tau_g, k x k dilation ignoring
    out-of-image pixels, then only pixels strictly inside the clip range (numpy, independent)."""
    lo, hi = amb.depth_range
    z = np.pad(np.clip(depth, lo, hi), ((0, 0), (1, 1), (1, 1)), mode="edge")
    gx = z[:, 1:-1, 2:] - z[:, 1:-1, :-2]
    gy = z[:, 2:, 1:-1] - z[:, :-2, 1:-1]
    edge = np.hypot(gx, gy) >= amb.threshold(depth.shape[-1])
    v, h, w = depth.shape
    r = amb.kernel_size // 2
    padded = np.pad(edge, ((0, 0), (r, r), (r, r)))
    dilated = np.zeros_like(edge)
    for dy in range(amb.kernel_size):
        for dx in range(amb.kernel_size):
            dilated |= padded[:, dy:dy + h, dx:dx + w]
    return dilated & (depth > lo) & (depth < hi)


@pytest.mark.parametrize("row", ["focusgs", "mask_random"])
def test_mask_scores_match_numpy_counts(row):
    """Recall / precision / IoU of the query mask equal pixel counts against an oracle from the reference renderer."""
    torch.manual_seed(0)
    model = FocusGS(tiny_config(row)).eval()
    sample = tiny_sample(height=16, width=32)  # small enough for the brute-force reference renderer
    res = evaluate_sample(model, sample)
    with torch.no_grad():
        recon = model(sample)  # eval mode: same key-seeded query sampling as inside evaluate_sample
        b, v = recon.base, sample.inputs
        ref_rgb, _, _ = rasterize_reference(b.means, b.quats, b.scales, b.opacities, b.colors, v.viewmats, v.Ks,
                                            v.width, v.height)
    oracle = _numpy_oracle(ref_rgb.numpy().astype(np.float64), v.images.numpy().astype(np.float64),
                           model.config.ambiguity.oracle_top_fraction)
    pred = recon.mask.numpy()
    tp = (pred & oracle).sum()
    expect = {"recall": tp / oracle.sum(), "precision": tp / pred.sum(), "iou": tp / (pred | oracle).sum(),
              "fraction": pred.mean()}
    assert res["mask"] is not None
    for k, val in expect.items():
        assert res["mask"][k] == pytest.approx(val, abs=2e-3), k  # a few near-tied error pixels may swap


def test_oracle_row_scores_one_and_rows_without_a_mask_score_none():
    torch.manual_seed(0)
    sample = tiny_sample()
    oracle = evaluate_sample(FocusGS(tiny_config("mask_oracle")).eval(), sample)["mask"]
    assert oracle["recall"] == oracle["precision"] == oracle["iou"] == 1.0
    for row in ("pixel_baseline", "random_completion"):
        assert evaluate_sample(FocusGS(tiny_config(row)).eval(), sample)["mask"] is None, row


def test_evaluate_averages_mask_scores_over_samples():
    torch.manual_seed(0)
    model = FocusGS(tiny_config("focusgs")).eval()
    samples = [tiny_sample(seed=0), tiny_sample(seed=1)]
    res = evaluate(model, samples, device="cpu", warmup=0)
    rows = res.per_sample
    assert res.mask["recall"] == pytest.approx((rows[0]["mask"]["recall"] + rows[1]["mask"]["recall"]) / 2)
    assert "Query mask vs oracle error mask" in res.markdown()
    assert evaluate(FocusGS(tiny_config("pixel_baseline")).eval(), samples, device="cpu", warmup=0).mask is None


def test_input_views_and_regions_match_an_independent_recount():
    """``input`` scores the re-rendered inputs; region PSNRs and the completion's weight share equal numpy
    recounts from the brute-force reference renderer (with 0/1 colours marking G_comp)."""
    torch.manual_seed(0)
    model = FocusGS(tiny_config("focusgs")).eval()
    sample = dataclasses.replace(tiny_sample(height=16, width=32), novel=[True, True, False, True, False, True])
    res = evaluate_sample(model, sample)
    n_novel, n_input = sum(sample.novel), len(sample.novel) - sum(sample.novel)
    assert n_novel > 0 and n_input > 0
    # per-image PSNRs averaged: the mean over all targets is the view-weighted mean of the two groups
    assert res["all"]["psnr"] == pytest.approx((res["novel"]["psnr"] * n_novel + res["input"]["psnr"] * n_input)
                                               / (n_novel + n_input), rel=1e-5)
    with torch.no_grad():
        recon = model(sample)
        g, t = recon.gaussians, sample.targets
        rgb, _, alpha = rasterize_reference(g.means, g.quats, g.scales, g.opacities, g.colors, t.viewmats, t.Ks,
                                            t.width, t.height)
        marker = torch.zeros_like(g.colors)
        marker[recon.base.count:] = 1.0
        weight, _, _ = rasterize_reference(g.means, g.quats, g.scales, g.opacities, marker, t.viewmats, t.Ks,
                                           t.width, t.height)
        b = recon.base
        base_rgb, _, _ = rasterize_reference(b.means, b.quats, b.scales, b.opacities, b.colors, t.viewmats, t.Ks,
                                             t.width, t.height)
    regions = res["regions"]
    region = _numpy_manifold(t.depths.numpy(), model.config.ambiguity)
    err = ((rgb.clamp(0, 1) - t.images) ** 2).mean(-1).numpy().astype(np.float64)
    w = weight[..., 0].numpy()
    assert 0 < region.mean() < 1
    assert regions["fraction"] == pytest.approx(region.mean(), abs=1e-6)
    assert regions["psnr_in"] == pytest.approx(-10 * np.log10(err[region].mean()), abs=1e-3)
    assert regions["psnr_out"] == pytest.approx(-10 * np.log10(err[~region].mean()), abs=1e-3)
    assert regions["extra_weight_in"] == pytest.approx(w[region].mean(), abs=1e-4)
    assert regions["extra_weight_out"] == pytest.approx(w[~region].mean(), abs=1e-4)
    assert 0 < regions["extra_weight_in"] < alpha.numpy()[region].mean() + 1e-6
    base_err = ((base_rgb.clamp(0, 1) - t.images) ** 2).mean(-1).numpy().astype(np.float64)
    assert regions["base_psnr_in"] == pytest.approx(-10 * np.log10(base_err[region].mean()), abs=1e-3)
    assert regions["base_psnr_out"] == pytest.approx(-10 * np.log10(base_err[~region].mean()), abs=1e-3)
    assert abs(regions["base_psnr_in"] - regions["psnr_in"]) > 1e-3  # G_comp changes the render there
    # holes: pixels of rendered alpha < 0.5 per view group, and their share of the group's squared error
    hole = alpha.numpy() < 0.5
    assert 0 < hole.mean() < 1
    for name, flag in (("novel", True), ("input", False)):
        views = [i for i, n in enumerate(sample.novel) if n == flag]
        h, e = hole[views], err[views]
        assert res["coverage"][f"holes_{name}"] == pytest.approx(h.mean(), abs=2 / h.size), name
        assert res["coverage"][f"hole_error_share_{name}"] == pytest.approx(e[h].sum() / e.sum(), abs=1e-3), name


def test_rows_without_extra_gaussians_report_no_weight_share():
    torch.manual_seed(0)
    regions = evaluate_sample(FocusGS(tiny_config("pixel_baseline")).eval(), tiny_sample())["regions"]
    assert regions["psnr_in"] is not None and regions["extra_weight_in"] is None and regions["base_psnr_in"] is None


def test_surface_holes_count_only_ground_truth_surface_pixels_with_a_sky():
    """With a predicted sky, ``surface_holes_*`` are the pixels of reference-rendered alpha < 0.5 where the GT
    depth is > 0 (a GT-sky band is left out), with their share of the squared error; without a sky they are None."""
    from focusgs_warp.model.sky import SkyConfig

    torch.manual_seed(0)
    sample = dataclasses.replace(tiny_sample(height=16, width=32), novel=[True, True, False, True, False, True])
    depths = sample.targets.depths.clone()
    depths[:, :4] = 0.0  # the top rows are sky in the ground truth
    sample = dataclasses.replace(sample, targets=dataclasses.replace(sample.targets, depths=depths))
    plain = evaluate_sample(FocusGS(tiny_config("pixel_baseline")).eval(), sample)["coverage"]
    assert plain["surface_holes_novel"] is None and plain["holes_novel"] is not None
    model = FocusGS(dataclasses.replace(tiny_config("pixel_baseline"), sky=SkyConfig())).eval()
    res = evaluate_sample(model, sample)["coverage"]
    with torch.no_grad():
        recon = model(sample)
        g, t = recon.gaussians, sample.targets
        _, _, alpha = rasterize_reference(g.means, g.quats, g.scales, g.opacities, g.colors, t.viewmats, t.Ks,
                                          t.width, t.height)
        pred = recon.render(t).rgb.clamp(0, 1)
    hole = (alpha.numpy() < 0.5) & (depths.numpy() > 0)
    err = ((pred - t.images) ** 2).mean(-1).numpy().astype(np.float64)
    assert 0 < hole.mean() < (alpha.numpy() < 0.5).mean()  # the sky band's holes are left out
    for name, flag in (("novel", True), ("input", False)):
        views = [i for i, n in enumerate(sample.novel) if n == flag]
        h, e = hole[views], err[views]
        assert res[f"surface_holes_{name}"] == pytest.approx(h.mean(), abs=2 / h.size), name
        assert res[f"surface_hole_error_share_{name}"] == pytest.approx(e[h].sum() / e.sum(), abs=1e-3), name
