"""Mask diagnostics: scores on hand-counted masks, random / RGB-edge / oracle generators, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.eval.masks import mask_scores, oracle_error_mask, random_mask, rgb_edge_mask


def test_scores_hand_counted(device):
    """Recall/precision/IoU per view and pooled match counts done by hand; undefined ratios are NaN."""
    pred = torch.zeros(2, 2, 4, dtype=torch.bool)
    target = torch.zeros(2, 2, 4, dtype=torch.bool)
    pred[0, 0, :3] = True            # 3 predicted
    target[0, 0, 1:] = True          # 3 target, overlap 2, union 4
    pred[1, 1, 0] = True             # view 1: target empty
    s = mask_scores(pred.to(device), target.to(device))
    assert s.recall[0] == pytest.approx(2 / 3) and s.precision[0] == pytest.approx(2 / 3)
    assert s.iou[0] == pytest.approx(0.5)
    assert math.isnan(s.recall[1]) and s.precision[1] == 0.0 and s.iou[1] == 0.0
    assert s.overall_recall == pytest.approx(2 / 3) and s.overall_precision == pytest.approx(2 / 4)
    assert s.overall_iou == pytest.approx(2 / 5)
    perfect = mask_scores(target.to(device), target.to(device))
    assert perfect.overall_iou == 1.0 and perfect.overall_recall == 1.0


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


def test_bad_input():
    """Wrong shapes, dtypes and fractions raise naming the argument."""
    m = torch.zeros(1, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="target"):
        mask_scores(m, torch.zeros(1, 4, 5, dtype=torch.bool))
    with pytest.raises(TypeError, match="pred"):
        mask_scores(m.float(), m)
    with pytest.raises(ValueError, match="images"):
        rgb_edge_mask(torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="kernel_size"):
        rgb_edge_mask(torch.zeros(1, 4, 4, 3), kernel_size=2)
    with pytest.raises(ValueError, match="top_fraction"):
        oracle_error_mask(torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, 3), top_fraction=0.0)
    with pytest.raises(ValueError, match="gt"):
        oracle_error_mask(torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, 1))
