"""Mask diagnostics: scores on hand-counted masks, bad input (the generators: tests/model/test_query_sources.py)."""

from __future__ import annotations

import math

import pytest
import torch

from focusgs_warp.eval.masks import mask_scores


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


def test_bad_input():
    """Wrong shapes and dtypes raise naming the argument."""
    m = torch.zeros(1, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="target"):
        mask_scores(m, torch.zeros(1, 4, 5, dtype=torch.bool))
    with pytest.raises(TypeError, match="pred"):
        mask_scores(m.float(), m)
