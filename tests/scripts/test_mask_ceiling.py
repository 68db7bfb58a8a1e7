"""scripts/mask_ceiling.py: pooled ceilings from error sums, and the oracle mask of a given size."""

import math

import numpy as np
import pytest
import torch


def test_ceilings_from_pooled_sums(load_script):
    """Against errors built pixel by pixel: 20 pixels inside at MSE 0.05, 80 outside at 0.01."""
    mod = load_script("mask_ceiling")
    inside, outside = [0.05] * 20, [0.01] * 80
    got = mod.ceilings(sum(inside), 20, sum(outside), 80)
    assert got["fraction"] == pytest.approx(0.2)
    assert got["psnr_in"] == pytest.approx(-10 * math.log10(0.05))
    assert got["pooled"] == pytest.approx(-10 * math.log10((sum(inside) + sum(outside)) / 100))
    assert got["gain_perfect"] == pytest.approx(-10 * math.log10(sum(outside) / 100) - got["pooled"])
    assert got["gain_at_outside_level"] == pytest.approx(20.0 - got["pooled"])
    assert mod.ceilings(0.0, 0, 1.0, 100)["psnr_in"] is None  # an empty mask has no inside


def test_oracle_sum_drops_the_top_pixels_of_each_view(load_script):
    """The error left after the top 25 % of every view (not of all views pooled) is made perfect."""
    mod = load_script("mask_ceiling")
    rng = np.random.default_rng(0)
    err = rng.random((3, 4, 5))
    err[0] *= 10.0  # one view far worse: a pooled top-k would take only its pixels
    kept = sum(np.sort(v.ravel())[:-5].sum() for v in err)
    assert mod.oracle_sum(torch.from_numpy(err), 0.25) == pytest.approx(kept)
    assert mod.oracle_sum(torch.from_numpy(err), 0.0) == pytest.approx(err.sum())
