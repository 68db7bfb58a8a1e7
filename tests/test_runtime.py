"""focusgs_warp.runtime: torch <-> Warp views."""

import numpy as np
import torch
import warp as wp

from focusgs_warp.kernels.generic import vec
from focusgs_warp.runtime import init, torch_view, wp_view


def test_wp_view_shares_storage():
    init()
    t = torch.zeros(4, 3)
    torch_view(wp_view(t, vec(3, wp.float32)))[2, 1] = 5.0
    assert t[2, 1] == 5.0


def test_wp_view_of_empty_tensors_with_any_strides():
    """Empty tensors made from numpy keep zero strides, which .contiguous() leaves and Warp's vector views reject."""
    init()
    for t in (torch.from_numpy(np.zeros((0, 3), np.float32)), torch.zeros(5, 0, 3)[:, :0].transpose(0, 1)):
        assert t.numel() == 0
        view = wp_view(t, vec(3, wp.float32))
        assert view.shape == t.shape[:-1] and view.dtype == vec(3, wp.float32)
