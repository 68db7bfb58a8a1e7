"""lift_flag / lift_segments / lift_sample through their launchers against numpy formulas."""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from focusgs_warp.kernels import lifting as kl
from focusgs_warp.runtime import wp_view

V, H, W = 2, 3, 4


def _maps(device):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.0, 20.0, size=(V, H, W)).astype(np.float32)
    depth[0, 0, 0] = 0.05  # below near_min: not lifted
    mask = rng.random((V, H, W)) < 0.6
    mask[0, 0, 0] = True
    return depth, mask, torch.from_numpy(depth).to(device), torch.from_numpy(mask).to(device)


def test_flag_and_scan(device, wdev):
    depth, mask, t_depth, t_mask = _maps(device)
    flags = torch.empty(V * H * W, dtype=torch.int32, device=device)
    slots = torch.empty_like(flags)
    kl.lift_flag_launch(wp_view(t_depth), wp_view(t_mask), 0.1, wp_view(flags))
    kl.lift_scan(wp_view(flags), wp_view(slots))
    expect = (mask & (depth > 0.1)).reshape(-1).astype(np.int32)
    assert flags.cpu().numpy().tolist() == expect.tolist() and expect[0] == 0
    assert slots.cpu().numpy().tolist() == (np.cumsum(expect) - expect).tolist()


def test_segments_follow_the_ray_formula(device, wdev):
    """p = o + t R K^-1 [x + 0.5, y + 0.5, 1], t in [max(d - Delta, near_min), d + Delta], rows in pixel order."""
    depth, mask, t_depth, t_mask = _maps(device)
    rng = np.random.default_rng(1)
    k_inv = np.linalg.inv(np.array([[5.0, 0, 2], [0, 6.0, 1.5], [0, 0, 1]]))[None].repeat(V, 0).astype(np.float32)
    rot = np.stack([np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in range(V)]).astype(np.float32)
    trans = rng.standard_normal((V, 3)).astype(np.float32)
    flags = torch.from_numpy((mask & (depth > 0.1)).reshape(-1).astype(np.int32)).to(device)
    slots = torch.cumsum(flags, 0, dtype=torch.int32) - flags
    s = int(flags.sum())
    out = {n: torch.empty(s, 3, device=device) for n in ("p0", "p1", "origins", "dirs")}
    out.update({n: torch.empty(s, device=device) for n in ("depth", "t_near", "t_far")})
    out.update({n: torch.empty(s, dtype=torch.int32, device=device) for n in ("view_index", "pixel_index")})
    cams = kl.lift_cameras(*[wp_view(torch.from_numpy(a).to(device), t) for a, t in
                             ((k_inv, wp.mat33), (rot, wp.mat33), (trans, wp.vec3))])
    views = {n: wp_view(t, wp.vec3 if t.dim() == 2 else None) for n, t in out.items()}
    kl.lift_segments_launch(wp_view(t_depth), wp_view(flags), wp_view(slots), cams, 0.1, 0.5, 0.1,
                            kl.lift_segments_out(**views))
    v, y, x = np.nonzero(mask & (depth > 0.1))
    d = depth[v, y, x].astype(np.float64)
    r = np.einsum("nij,nj->ni", rot[v] @ k_inv[v], np.stack([x + 0.5, y + 0.5, np.ones_like(x)], -1))
    near = np.maximum(d - (0.1 * d + 0.5), 0.1)
    far = d + 0.1 * d + 0.5
    got = {n: t.cpu().numpy() for n, t in out.items()}
    np.testing.assert_allclose(got["p0"], trans[v] + near[:, None] * r, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["p1"], trans[v] + far[:, None] * r, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["dirs"], r, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["t_near"], near, rtol=1e-6)
    assert got["view_index"].tolist() == v.tolist() and got["pixel_index"].tolist() == (y * W + x).tolist()


def test_sample_inverts_the_cdf(device, wdev):
    """Query q lands on the first segment with cdf > u * total, at p0 + u_position (p1 - p0)."""
    cdf = np.array([1.0, 1.0, 3.0, 6.0])  # segment 1 has length 0: never chosen
    p0 = np.arange(12, dtype=np.float32).reshape(4, 3)
    p1 = p0 + 1.0
    u_seg = np.array([0.0, 0.1666, 0.17, 0.5, 0.9999])
    u_pos = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    t = [torch.from_numpy(a).to(device) for a in (cdf, p0, p1, u_seg, u_pos)]
    pos = torch.empty(5, 3, device=device)
    seg = torch.empty(5, dtype=torch.int32, device=device)
    tq = torch.empty(5, device=device)
    kl.lift_sample_launch(wp_view(t[0]), wp_view(t[1], wp.vec3), wp_view(t[2], wp.vec3), wp_view(t[3]), wp_view(t[4]),
                          wp_view(pos, wp.vec3), wp_view(seg), wp_view(tq))
    expect = np.searchsorted(cdf, u_seg * cdf[-1], side="right")
    assert seg.cpu().tolist() == expect.tolist() == [0, 0, 2, 3, 3]  # u * total = 3.0 is not > cdf[2]
    np.testing.assert_allclose(pos.cpu().numpy(), p0[expect] + u_pos[:, None].astype(np.float32), rtol=1e-6)


def test_race_candidates_match_the_hash_reference(device, wdev):
    """lift_race: every candidate's arrival time, position, segment and last flag equal the numpy twin's (the
    same PCG hashes; times to float64 rounding of log), for keys past 2^31 too."""
    from focusgs_warp.reference.ambiguity import race_candidates_reference

    keys = np.array([0, 7, 123456, 2**31 + 5, 3 * 2**31 + 1], dtype=np.int64)
    rates = np.array([1.0, 0.5, 2.0, 1.0, 3.5])
    counts = np.array([3, 1, 4, 2, 5], dtype=np.int32)
    slots = (np.cumsum(counts) - counts).astype(np.int32)
    n = int(counts.sum())
    times = torch.empty(n, dtype=torch.float64, device=device)
    t = torch.empty(n, dtype=torch.float32, device=device)
    seg = torch.empty(n, dtype=torch.int32, device=device)
    last = torch.empty(n, dtype=torch.int8, device=device)
    ins = [torch.from_numpy(a).to(device) for a in (keys, rates, slots, counts)]
    kl.lift_race_launch(*(wp_view(x) for x in ins), 424242, wp_view(times), wp_view(t), wp_view(seg), wp_view(last))
    ref = race_candidates_reference(keys, rates, counts, 424242)
    np.testing.assert_allclose(times.cpu().numpy(), ref["times"], rtol=1e-13)
    assert np.array_equal(t.cpu().numpy(), ref["t"]) and np.array_equal(seg.cpu().numpy(), ref["segment"])
    assert np.array_equal(last.cpu().numpy().astype(bool), ref["last"])
    assert len(set(ref["t"].tolist())) == n  # distinct streams: no key, index or seed collapsed
