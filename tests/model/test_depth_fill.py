"""focusgs_warp/model/depth_fill.py: the windowed depth range against a direct loop over each window (hole filling
itself is tested in tests/model/test_query_sources.py, beside the mask it feeds)."""

import pytest
import torch

from focusgs_warp.model.depth_fill import window_range


def test_window_range_is_the_valid_min_and_max_of_each_window():
    g = torch.Generator().manual_seed(1)
    depth = torch.rand(2, 6, 7, generator=g) * 50
    valid = torch.rand(2, 6, 7, generator=g) > 0.3
    valid[1, :3, :3] = False  # a pixel whose whole 3x3 window is invalid keeps its own depth
    lo, hi = window_range(depth, valid, 3)
    for v in range(2):
        for y in range(6):
            for x in range(7):
                win = [(depth[v, j, i].item()) for j in range(max(0, y - 1), min(6, y + 2))
                       for i in range(max(0, x - 1), min(7, x + 2)) if valid[v, j, i]]
                want = (min(win), max(win)) if win else (depth[v, y, x].item(),) * 2
                assert (lo[v, y, x].item(), hi[v, y, x].item()) == pytest.approx(want), (v, y, x)
    with pytest.raises(ValueError, match="k"):
        window_range(depth, valid, 4)
