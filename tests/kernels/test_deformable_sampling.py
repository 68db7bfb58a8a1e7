"""deformable_sample_* kernels through their launchers against a numpy brute force of the bilinear formula."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from focusgs_warp.kernels import deformable_sampling as kd
from focusgs_warp.runtime import wp_view

V, Q, P, G, C = 2, 5, 6, 2, 4
SIZES = ((4, 5), (2, 3))  # (H, W) of the two levels
L = len(SIZES)


def _np_bilinear(fmap, u, v):
    """fmap [C, H, W] at unit (u, v): pixel (u W - 0.5, v H - 0.5), corners outside 0 (grid_sample, zeros)."""
    _, h, w = fmap.shape
    px, py = u * w - 0.5, v * h - 0.5
    x0, y0 = int(np.floor(px)), int(np.floor(py))
    out = np.zeros(fmap.shape[0])
    for x, wx in ((x0, x0 + 1 - px), (x0 + 1, px - x0)):
        for y, wy in ((y0, y0 + 1 - py), (y0 + 1, py - y0)):
            if 0 <= x < w and 0 <= y < h:
                out += wx * wy * fmap[:, y, x]
    return out


def _np_forward(maps, uvn, weights):
    out = np.zeros((Q, C))
    for q in range(Q):
        for v in range(V):
            for l, fmap in enumerate(maps):
                for p in range(P):
                    s = _np_bilinear(fmap[v], *uvn[v, q, p])
                    out[q] += np.repeat(weights[q, v, l, p], C // G) * s
    return out


def _case(seed=0):
    rng = np.random.default_rng(seed)
    maps = [rng.standard_normal((V, C, h, w)) for h, w in SIZES]
    uvn = rng.uniform(-0.3, 1.3, size=(V, Q, P, 2))
    uvn[0, 0, :6] = [[0.0, 0.5], [1.0, 0.5], [0.5, 0.0], [0.5, 1.0], [-0.5, 0.3], [1.5, 1.5]]  # borders, grid +-2
    uvn[1, 0, 0] = [0.1, 0.125]  # pixel (0, 0) of level 0 exactly (integer source coordinates)
    uvn[1, 0, 1] = [-0.6, 2.0]  # far outside: grid clamped
    weights = rng.uniform(0.1, 1.0, size=(Q, V, L, P, G))
    weights[1, 0] = 0.0  # a whole (query, view) pair unseen
    weights[2, 1, 0, :2, 0] = 0.0  # single zero weights
    return maps, uvn, weights


def _arrays(maps, uvn, weights, dtype, device):
    feats = np.concatenate([m.transpose(0, 2, 3, 1).reshape(V, -1, C) for m in maps], axis=1)
    t = [torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype) for a in (feats, uvn, weights)]
    vec2 = wp.vec2d if dtype == torch.float64 else wp.vec2
    return t, (wp_view(t[0]), wp_view(t[1], vec2), wp_view(t[2].reshape(Q, V, L * P, G))), kd.deformable_levels(SIZES)


def _tol(dtype):
    return dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-11, atol=1e-11)


FWD = [kd.deformable_sample_fwd_launch, kd.deformable_sample_fwd_rows_launch]  # per (q, c) and per q: equal
BWD_FEATURES = [kd.deformable_sample_bwd_features_launch, kd.deformable_sample_bwd_features_rows_launch]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("launch", FWD, ids=["per_channel", "rows"])
def test_fwd_is_the_weighted_bilinear_sum(device, wdev, dtype, launch):
    maps, uvn, weights = _case()
    _, (feats, uv, w4), levels = _arrays(maps, uvn, weights, dtype, device)
    out = torch.full((Q, C), float("nan"), dtype=dtype, device=device)  # every element written
    launch(feats, uv, w4, levels, wp_view(out))
    torch.testing.assert_close(out.cpu().double(), torch.from_numpy(_np_forward(maps, uvn, weights)), **_tol(dtype))


@pytest.mark.parametrize("launch", FWD, ids=["per_channel", "rows"])
def test_fwd_reads_the_pixel_at_its_centre(device, wdev, launch):
    """uvn = (x + 0.5) / W reads pixel x exactly; u = 0 (the left edge) reads half of column 0."""
    fmap = np.arange(20, dtype=np.float64).reshape(1, 1, 4, 5)
    uvn = np.array([[[[2.5 / 5, 1.5 / 4], [0.0, 1.5 / 4]]]])  # [V=1, Q=1, P=2, 2]
    weights = np.array([1.0, 0.0])[None, None, None, :, None]  # second point has weight 0
    feats = torch.from_numpy(fmap.transpose(0, 2, 3, 1).reshape(1, 20, 1).copy()).to(device)
    out = torch.empty(1, 1, dtype=torch.float64, device=device)
    launch(wp_view(feats), wp_view(torch.from_numpy(uvn).to(device), wp.vec2d),
           wp_view(torch.from_numpy(weights.reshape(1, 1, 2, 1)).to(device)), kd.deformable_levels([(4, 5)]),
           wp_view(out))
    assert out.item() == 7.0  # row 1, column 2
    weights[..., 1, :] = 1.0
    launch(wp_view(feats), wp_view(torch.from_numpy(uvn).to(device), wp.vec2d),
           wp_view(torch.from_numpy(weights.reshape(1, 1, 2, 1)).to(device)), kd.deformable_levels([(4, 5)]),
           wp_view(out))
    assert out.item() == 7.0 + 0.5 * 5.0  # left edge of row 1: half of pixel (0, 1), half zero padding


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("launch", BWD_FEATURES, ids=["per_channel", "rows"])
def test_feature_gradient_is_the_transposed_read(device, wdev, dtype, launch):
    """out is linear in the maps: adj_feats = J^T adj_out, J from reading unit maps one pixel at a time."""
    maps, uvn, weights = _case(1)
    adj_out = np.random.default_rng(2).standard_normal((Q, C))
    _, (_, uv, w4), levels = _arrays(maps, uvn, weights, dtype, device)
    adj_feats = torch.zeros(V, sum(h * w for h, w in SIZES), C, dtype=dtype, device=device)
    launch(uv, w4, levels, wp_view(torch.from_numpy(adj_out).to(device, dtype)), wp_view(adj_feats))
    expect = np.zeros(adj_feats.shape)
    start = 0
    for l, (h, w) in enumerate(SIZES):
        for v in range(V):
            for y in range(h):
                for x in range(w):
                    unit = [np.zeros((V, C, hh, ww)) for hh, ww in SIZES]
                    unit[l][v, :, y, x] = 1.0  # every channel at once: channel c only reads channel c
                    expect[v, start + y * w + x] = (adj_out * _np_forward(unit, uvn, weights)).sum(0)
        start += h * w
    torch.testing.assert_close(adj_feats.cpu().double(), torch.from_numpy(expect), **_tol(dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_weight_and_coordinate_gradients(device, wdev, dtype):
    """adj_weights = group dot of sample and adj_out (0 at a zero weight); adj_uvn = central differences."""
    maps, uvn, weights = _case(3)
    uvn[0, 0, :6] = uvn[1, 0, 0] = 0.4  # central differences need points off the pixel grid's kinks
    adj_out = np.random.default_rng(4).standard_normal((Q, C))
    (_, t_uvn, t_w), (feats, uv, w4), levels = _arrays(maps, uvn, weights, dtype, device)
    adj_w = torch.empty_like(t_w)
    adj_uvn = torch.empty_like(t_uvn)
    vec2 = wp.vec2d if dtype == torch.float64 else wp.vec2
    kd.deformable_sample_bwd_points_launch(feats, uv, w4, levels, wp_view(torch.from_numpy(adj_out).to(device, dtype)),
                                           wp_view(adj_w.reshape(Q, V, L * P, G)), wp_view(adj_uvn, vec2))
    expect_w = np.zeros(weights.shape)
    for q in range(Q):
        for v in range(V):
            for l, fmap in enumerate(maps):
                for p in range(P):
                    dots = (adj_out[q] * _np_bilinear(fmap[v], *uvn[v, q, p])).reshape(G, C // G).sum(1)
                    expect_w[q, v, l, p] = np.where(weights[q, v, l, p] != 0, dots, 0.0)
    torch.testing.assert_close(adj_w.cpu().double(), torch.from_numpy(expect_w), **_tol(dtype))
    expect_uvn = np.zeros(uvn.shape)
    eps = 1e-6
    for idx in np.ndindex(*uvn.shape):
        hi, lo = uvn.copy(), uvn.copy()
        hi[idx] += eps
        lo[idx] -= eps
        diff = _np_forward(maps, hi, weights) - _np_forward(maps, lo, weights)
        expect_uvn[idx] = (adj_out * diff).sum() / (2 * eps)
    torch.testing.assert_close(adj_uvn.cpu().double(), torch.from_numpy(expect_uvn),
                               **(dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-6, atol=1e-6)))
    assert (adj_uvn[1, 0, 1] == 0).all()  # clamped point: no gradient


def test_empty_launches_are_skipped(device, wdev):
    """Q = 0: every launcher returns without launching (nothing to write)."""
    feats = torch.zeros(V, 20, C, device=device)
    uvn = torch.zeros(V, 0, P, 2, device=device)
    w4 = torch.zeros(0, V, P, G, device=device)
    out = torch.zeros(0, C, device=device)
    levels = kd.deformable_levels([(4, 5)])
    for fwd, bwd in zip(FWD, BWD_FEATURES):
        fwd(wp_view(feats), wp_view(uvn, wp.vec2), wp_view(w4), levels, wp_view(out))
        bwd(wp_view(uvn, wp.vec2), wp_view(w4), levels, wp_view(out), wp_view(feats))
    kd.deformable_sample_bwd_points_launch(wp_view(feats), wp_view(uvn, wp.vec2), wp_view(w4), levels, wp_view(out),
                                           wp_view(w4), wp_view(uvn, wp.vec2))
    assert not feats.any()


def test_levels_struct():
    levels = kd.deformable_levels([(4, 5), (2, 3)])
    assert levels.count == 2 and list(levels.start)[:3] == [0, 20, 0] and list(levels.width)[:2] == [5, 3]
    with pytest.raises(ValueError, match="levels"):
        kd.deformable_levels([(1, 1)] * (kd.MAX_LEVELS + 1))


def test_nan_coordinate_reads_nothing(device, wdev):
    """A NaN coordinate (with a non-zero weight) reads nothing and gets no gradient: outputs stay finite."""
    maps, uvn, weights = _case(5)
    uvn[0, 1, 2] = [np.nan, 0.5]
    (_, t_uvn, t_w), (feats, uv, w4), levels = _arrays(maps, uvn, weights, torch.float32, device)
    outs = [torch.empty(Q, C, device=device) for _ in FWD]
    for launch, out in zip(FWD, outs):
        launch(feats, uv, w4, levels, wp_view(out))
    uvn[0, 1, 2] = [5.0, 0.5]  # the same point far outside: the expected value
    expect = torch.from_numpy(_np_forward(maps, uvn, weights))
    for out in outs:
        torch.testing.assert_close(out.cpu().double(), expect, **_tol(torch.float32))
    adj_w, adj_uvn = torch.empty_like(t_w), torch.empty_like(t_uvn)
    kd.deformable_sample_bwd_points_launch(feats, uv, w4, levels, wp_view(torch.ones(Q, C, device=device)),
                                           wp_view(adj_w.reshape(Q, V, L * P, G)), wp_view(adj_uvn, wp.vec2))
    assert (adj_uvn[0, 1, 2] == 0).all() and (adj_w[1, 0, :, 2] == 0).all() and torch.isfinite(adj_uvn).all()
