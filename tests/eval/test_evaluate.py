"""evaluate_sample / evaluate: the query-mask diagnostics against the oracle error mask."""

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
