"""sparse_conv_* kernels through their launchers against numpy gathers / einsums on a random neighbour table."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from focusgs_warp.kernels import sparse_conv as sc
from focusgs_warp.runtime import wp_view

M, KK = 37, 27


def _case(c_in, c_out, dtype, device, seed=0):
    rng = np.random.default_rng(seed)
    nbr = rng.integers(-1, M, size=(M, KK)).astype(np.int32)  # -1 = missing neighbour
    x = rng.standard_normal((M, c_in))
    w = rng.standard_normal((KK, c_in, c_out))
    b = rng.standard_normal(c_out)
    t = [torch.from_numpy(a).to(dtype=dtype, device=device) for a in (x, w, b)]
    return (nbr, x, w, b), [torch.from_numpy(nbr).to(device)] + t


def _np_conv(nbr, x, w, b):
    xg = np.where(nbr[..., None] >= 0, x[np.maximum(nbr, 0)], 0.0)  # [M, KK, C_in]
    return np.einsum("mki,kio->mo", xg, w) + b


def _tol(dtype):
    return dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("with_bias", [True, False])
def test_fwd_is_the_gathered_gemm(device, wdev, dtype, with_bias):
    (nbr, x, w, b), (t_nbr, t_x, t_w, t_b) = _case(3, 5, dtype, device)
    y = torch.empty(M, 5, dtype=dtype, device=device)
    sc.sparse_conv_fwd_launch(wp_view(t_x), wp_view(t_nbr), wp_view(t_w), wp_view(t_b) if with_bias else None,
                              wp_view(y))
    expect = _np_conv(nbr, x, w, b if with_bias else np.zeros(5))
    torch.testing.assert_close(y.cpu().double(), torch.from_numpy(expect), **_tol(dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tile_fwd_equals_fwd(device, wdev, dtype):
    """The tiled forward (channels divisible by 8) is the same gathered GEMM."""
    (nbr, x, w, b), (t_nbr, t_x, t_w, t_b) = _case(16, 8, dtype, device, seed=1)
    y = torch.empty(M, 8, dtype=dtype, device=device)
    sc.sparse_conv_tile_fwd_launch(wp_view(t_x), wp_view(t_nbr.t().contiguous()), wp_view(t_w),
                                   wp_view(t_b.reshape(1, -1)), wp_view(y))
    torch.testing.assert_close(y.cpu().double(), torch.from_numpy(_np_conv(nbr, x, w, b)), **_tol(dtype))


@pytest.mark.parametrize("tiled", [False, True])
def test_weight_and_bias_grads(device, wdev, tiled, monkeypatch):
    """adj_w[k] = sum_m x[nbr[m, k]] adj_y[m]^T (over several row chunks); adj_b = column sums."""
    (nbr, x, _w, _b), (t_nbr, t_x, t_w, _t_b) = _case(8, 8, torch.float64, device, seed=2)
    adj_y = np.random.default_rng(3).standard_normal((M, 8))
    t_adj = torch.from_numpy(adj_y).to(device)
    adj_w = torch.empty_like(t_w)
    nbr_arg = t_nbr.t().contiguous() if tiled else t_nbr
    monkeypatch.setattr(sc, "_WEIGHT_CHUNK_ROWS", 16)  # three chunks of rows exercise the fixed-order reduction
    sc.sparse_conv_weight_grad(wp_view(t_x), wp_view(t_adj), wp_view(nbr_arg), wp_view(adj_w), tiled=tiled)
    xg = np.where(nbr[..., None] >= 0, x[np.maximum(nbr, 0)], 0.0)
    torch.testing.assert_close(adj_w.cpu(), torch.from_numpy(np.einsum("mki,mo->kio", xg, adj_y)), **_tol(torch.float64))
    adj_b = torch.empty(8, dtype=torch.float64, device=device)
    sc.sparse_conv_bwd_bias_launch(wp_view(t_adj), wp_view(adj_b))
    torch.testing.assert_close(adj_b.cpu(), torch.from_numpy(adj_y.sum(0)), **_tol(torch.float64))


@pytest.mark.parametrize("mean", [True, False])
def test_segment_reduce_and_gather(device, wdev, mean):
    """Pooling sums / means rows per segment; gathering copies (or divides) them back; the empty segment is 0."""
    rng = np.random.default_rng(4)
    seg = np.array([2, 0, 2, 1, 2, 0, 4], dtype=np.int32)  # segment 3 is empty
    rows = np.argsort(seg, kind="stable").astype(np.int32)
    start = np.concatenate([[0], np.cumsum(np.bincount(seg, minlength=5))]).astype(np.int32)
    x = rng.standard_normal((7, 3))
    t = [torch.from_numpy(a).to(device) for a in (rows, start, seg, x)]
    pooling = sc.sparse_pooling(wp_view(t[0]), wp_view(t[1]), wp_view(t[2]))
    out = torch.empty(5, 3, dtype=torch.float64, device=device)
    sc.sparse_conv_segment_reduce_launch(wp_view(t[3]), pooling, wp_view(out), mean=mean)
    sums = np.stack([x[seg == v].sum(0) for v in range(5)])
    sizes = np.bincount(seg, minlength=5)[:, None]
    expect = sums / np.maximum(sizes, 1) if mean else sums
    torch.testing.assert_close(out.cpu(), torch.from_numpy(expect))
    back = torch.empty(7, 3, dtype=torch.float64, device=device)
    sc.sparse_conv_gather_launch(wp_view(out), pooling, wp_view(back), mean=mean)
    gathered = expect[seg] / (sizes[seg] if mean else 1)
    torch.testing.assert_close(back.cpu(), torch.from_numpy(gathered))
