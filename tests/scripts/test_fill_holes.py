"""scripts/fill_holes.py: hole pixels (alpha below the eval's threshold) taken from the filler, the rest kept."""

import pytest
import torch


def test_filled_takes_the_filler_exactly_at_the_holes(load_script):
    mod = load_script("fill_holes")
    torch.manual_seed(0)
    pred, filler = torch.rand(2, 4, 5, 3), torch.rand(2, 4, 5, 3)
    alpha = torch.rand(2, 4, 5)
    alpha[0, 0, 0] = mod.HOLE_ALPHA  # at the threshold: covered, not a hole
    got = mod.filled(pred, alpha, filler)
    for idx in torch.cartesian_prod(torch.arange(2), torch.arange(4), torch.arange(5)).tolist():
        v, y, x = idx
        want = filler[v, y, x] if alpha[v, y, x] < 0.5 else pred[v, y, x]
        assert torch.equal(got[v, y, x], want), idx
    assert 0 < (alpha < 0.5).sum() < alpha.numel()


def test_filled_rejects_mismatched_shapes(load_script):
    mod = load_script("fill_holes")
    with pytest.raises(ValueError, match="pred, alpha, filler"):
        mod.filled(torch.rand(2, 4, 5, 3), torch.rand(2, 4, 6), torch.rand(2, 4, 5, 3))
