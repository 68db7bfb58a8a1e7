"""key_points_* kernels through their launchers against a plain float64 torch brute force of the formula."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from focusgs_warp.kernels import key_points as kk
from focusgs_warp.runtime import wp_view

IMAGE = (30, 40)  # H, W pixels
EPS = 1e-5
FIX = 0.45


def _rotation(q):
    """Rotation matrix of one quaternion (w, x, y, z) after dividing by max(|q|, 1e-12)."""
    w, x, y, z = q / torch.linalg.vector_norm(q).clamp_min(1e-12)  # (sqrt's gradient at 0 would be NaN)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def _reference(means, scales, quats, learned, Ks, viewmats):
    """uvn [V, Q, P, 2] and mask [V, Q, P], one point and one view at a time (z <= eps divides by eps)."""
    H, W = IMAGE
    Q, V = means.shape[0], Ks.shape[0]
    fixed = [torch.zeros(3, dtype=means.dtype)]
    for axis in range(3):
        for sign in (1.0, -1.0):
            e = torch.zeros(3, dtype=means.dtype)
            e[axis] = sign * FIX
            fixed.append(e)
    uvn, mask = [[[None] * Q for _ in range(V)] for _ in range(2)]
    for q in range(Q):
        R = _rotation(quats[q])
        offsets = fixed + list(learned[q])
        for v in range(V):
            pts_uv, pts_mask = [], []
            for off in offsets:
                c = viewmats[v, :3, :3] @ (means[q] + R @ (off * scales[q])) + viewmats[v, :3, 3]
                front = bool(c[2].detach() > EPS)
                zs = c[2] if front else torch.tensor(EPS, dtype=c.dtype)
                u = (Ks[v, 0, 0] * c[0] / zs + Ks[v, 0, 2]) / W
                w = (Ks[v, 1, 1] * c[1] / zs + Ks[v, 1, 2]) / H
                pts_uv.append(torch.stack([u, w]))
                pts_mask.append(front and 0 < u.item() < 1 and 0 < w.item() < 1)
            uvn[v][q], mask[v][q] = torch.stack(pts_uv), pts_mask
    return torch.stack([torch.stack(row) for row in uvn]), torch.tensor(mask).reshape(V, Q, len(offsets))


def _viewmat(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z])
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _case(Q, V, n_learned, seed=0):
    """Queries around the origin; the last camera sits among them (points behind it), big scales leave images."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1, 1, (Q, 3))
    scales = rng.uniform(0.1, 0.5, (Q, 3))
    scales[0] = 3.0
    quats = rng.standard_normal((Q, 4)) * rng.uniform(0.2, 3.0, (Q, 1))  # not normalised
    learned = rng.uniform(-3, 3, (Q, n_learned, 3))
    eyes = [(4.0, 0.0, 0.5), (0.0, 4.0, 0.0), (0.3, -0.2, 0.1)][-V:]
    viewmats = np.stack([_viewmat(e, (0.0, 0.0, 0.0) if i < 2 else (-1.0, 0.0, 0.0)) for i, e in enumerate(eyes)])
    Ks = np.tile([[30.0, 0.0, 20.0], [0.0, 28.0, 15.0], [0.0, 0.0, 1.0]], (V, 1, 1))
    Ks[:, 0, 1] = 0.7  # skew is not read (project_points uses fx, fy, cx, cy only)
    return [torch.tensor(a) for a in (means, scales, quats, learned, Ks, viewmats)]


def _views(tensors, dtype, device):
    s = wp.float64 if dtype == torch.float64 else wp.float32
    types = [wp.types.vector(3, s), wp.types.vector(3, s), wp.types.vector(4, s), wp.types.vector(3, s),
             wp.types.matrix((3, 3), s), wp.types.matrix((4, 4), s)]
    # (an empty tensor made from numpy keeps zero strides, which Warp's vector views reject)
    ts = [t.to(device, dtype).contiguous() if t.numel() else torch.empty(t.shape, dtype=dtype, device=device)
          for t in tensors]
    return ts, [wp_view(t, ty) for t, ty in zip(ts, types)], s


def _options(s):
    return kk.key_point_options(fix_scale=FIX, eps=EPS, image_size=IMAGE, scalar=s)


def _tol(dtype):
    return dict(rtol=2e-5, atol=2e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)


CASES = [(1, 1, 0), (5, 3, 2), (9, 2, 6), (4, 3, 0)]  # (Q, V, P_l)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("Q,V,n_learned", CASES)
def test_fwd_is_the_projected_key_points(device, wdev, dtype, Q, V, n_learned):
    case = _case(Q, V, n_learned, seed=Q + V)
    ref_uvn, ref_mask = _reference(*case)
    _, arrays, s = _views(case, dtype, device)
    P = 7 + n_learned
    uvn = torch.full((V, Q, P, 2), float("nan"), dtype=dtype, device=device)  # every element written
    mask = torch.zeros(V, Q, P, dtype=torch.bool, device=device)
    kk.key_points_fwd_launch(*arrays, _options(s), wp_view(uvn, wp.types.vector(2, s)), wp_view(mask))
    torch.testing.assert_close(uvn.cpu().double(), ref_uvn, **_tol(dtype))
    assert torch.equal(mask.cpu(), ref_mask)


def _reference_points(means, scales, quats, learned):
    """World key points [Q, P, 3] of the brute force's formula, all at once (to find the depths)."""
    signs = torch.tensor([FIX, -FIX] * 3)[:, None]
    fixed = torch.cat([torch.zeros(1, 3), torch.eye(3).repeat_interleave(2, 0) * signs])
    local = torch.cat([fixed.double()[None].expand(means.shape[0], 7, 3), learned], 1)
    rots = torch.stack([_rotation(q) for q in quats])
    return means[:, None] + torch.einsum("qij,qpj->qpi", rots, local * scales[:, None])


@pytest.mark.parametrize("Q,V,n_learned", [c for c in CASES if c[1] == 3])
def test_the_cases_have_points_behind_outside_and_inside(Q, V, n_learned):
    """The camera among the queries sees points behind it; the big query leaves the images; most are seen."""
    means, scales, quats, learned, Ks, viewmats = _case(Q, V, n_learned, seed=Q + V)
    uvn, mask = _reference(means, scales, quats, learned, Ks, viewmats)
    depth = torch.einsum("vij,qpj->vqpi", viewmats[:, :3, :3], _reference_points(means, scales, quats, learned))
    depth = (depth + viewmats[:, None, None, :3, 3])[..., 2]
    behind = depth <= EPS
    outside = ~behind & ~mask
    assert behind[-1].any() and outside.any() and mask.any() and not mask.all()
    assert torch.isfinite(uvn).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("Q,V,n_learned", CASES)
def test_bwd_is_the_reference_gradient(device, wdev, dtype, Q, V, n_learned):
    """Gradients of <adj_uvn, uvn> in means, scales, quats and learned offsets equal the brute force's autograd,
    points behind the camera included (their depth gets no gradient: they are divided by the constant eps)."""
    case = _case(Q, V, n_learned, seed=Q + V)
    case[2][-1] = 0.0 if Q > 3 else case[2][-1]  # a zero quaternion: R = I, gradient 0 (q / 1e-12)
    leaves = [t.clone().requires_grad_(True) for t in case[:4]]
    ref_uvn, _ = _reference(*leaves, *case[4:])
    P = 7 + n_learned
    adj_uvn = torch.randn(V, Q, P, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(Q))
    adj_uvn[:, 0] *= 1e-4  # the query whose points are far out of frame or behind: keep its gradient near O(1)
    want = torch.autograd.grad(ref_uvn, leaves, adj_uvn, allow_unused=True)
    want = [torch.zeros_like(t) if w is None else w for t, w in zip(leaves, want)]  # P_l = 0: no learned offsets
    ts, arrays, s = _views(case, dtype, device)
    got = [torch.full_like(t, float("nan")) for t in ts[:4]]  # every element written
    kk.key_points_bwd_launch(*arrays, _options(s), wp_view(adj_uvn.to(device, dtype), wp.types.vector(2, s)),
                             *(wp_view(g, a.dtype) for g, a in zip(got, arrays)))
    for name, g, w in zip(("means", "scales", "quats", "learned"), got, want):
        scale = max(float(w.abs().max()) if w.numel() else 0.0, 1.0)
        tol = 2e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(g.cpu().double() / scale, w / scale, rtol=tol, atol=tol, msg=name)
    if Q > 3:
        assert (got[2][-1] == 0).all()


def test_fixed_offsets_order(device, wdev):
    """Identity rotation, unit scales, one camera looking down +z: the 7 points are centre, +x, -x, +y, -y, +z, -z."""
    means = torch.tensor([[1.0, 0.5, 5.0]], dtype=torch.float64)
    quats = torch.tensor([[2.0, 0.0, 0.0, 0.0]], dtype=torch.float64)  # |q| = 2: normalised inside
    Ks = torch.tensor([[[10.0, 0.0, 20.0], [0.0, 10.0, 15.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    case = [means, torch.ones(1, 3, dtype=torch.float64), quats, torch.zeros(1, 0, 3, dtype=torch.float64), Ks,
            torch.eye(4, dtype=torch.float64)[None]]
    _, arrays, s = _views(case, torch.float64, device)
    uvn = torch.empty(1, 1, 7, 2, dtype=torch.float64, device=device)
    mask = torch.empty(1, 1, 7, dtype=torch.bool, device=device)
    kk.key_points_fwd_launch(*arrays, _options(s), wp_view(uvn, wp.vec2d), wp_view(mask))
    order = [(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    expect = []
    for d in order:
        x, y, z = (m + FIX * o for m, o in zip((1.0, 0.5, 5.0), d))
        expect.append([(10 * x / z + 20) / 40, (10 * y / z + 15) / 30])
    torch.testing.assert_close(uvn[0, 0].cpu(), torch.tensor(expect, dtype=torch.float64), rtol=0, atol=1e-14)
    assert mask.all()


def test_empty_launches(device, wdev):
    """Q = 0 skips both launches; V = 0 writes zero gradients (no view sees the points)."""
    Q, V, n_learned = 0, 2, 1
    case = _case(3, 2, n_learned)
    empty = [t[:0] for t in case[:4]] + case[4:]
    _, arrays, s = _views(empty, torch.float32, device)
    uvn = torch.empty(V, Q, 8, 2, device=device)
    kk.key_points_fwd_launch(*arrays, _options(s), wp_view(uvn, wp.vec2), 
                             wp_view(torch.empty(V, Q, 8, dtype=torch.bool, device=device)))
    no_views = case[:4] + [case[4][:0], case[5][:0]]
    ts, arrays, s = _views(no_views, torch.float32, device)
    got = [torch.full_like(t, float("nan")) for t in ts[:4]]
    kk.key_points_bwd_launch(*arrays, _options(s), wp_view(torch.empty(0, 3, 8, 2, device=device), wp.vec2),
                             *(wp_view(g, a.dtype) for g, a in zip(got, arrays)))
    assert all((g == 0).all() for g in got)
