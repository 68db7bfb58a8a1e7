"""lift_segments against the float64 numpy twin, geometric properties, edge cases and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from focusgs_warp.ops.lifting import camera_frames, lift_segments
from focusgs_warp.reference.ambiguity import lift_segments_reference

FIELDS = ("p0", "p1", "origins", "dirs", "depth", "t_near", "t_far", "view_index", "pixel_index")


def random_cameras(v: int, h: int, w: int, *, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Ks [V,3,3], viewmats [V,4,4])``: random rotations (QR, det +1), translations and intrinsics."""
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(v, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]
    viewmats = torch.eye(4, dtype=torch.float64).repeat(v, 1, 1)
    viewmats[:, :3, :3] = q
    viewmats[:, :3, 3] = torch.randn(v, 3, generator=g, dtype=torch.float64) * 3.0
    Ks = torch.zeros(v, 3, 3, dtype=torch.float64)
    Ks[:, 0, 0] = 0.8 * w + torch.rand(v, generator=g) * 10
    Ks[:, 1, 1] = 0.8 * w + torch.rand(v, generator=g) * 10
    Ks[:, 0, 2], Ks[:, 1, 2], Ks[:, 2, 2] = w / 2 + 0.3, h / 2 - 0.2, 1.0
    return Ks.float(), viewmats.float()


def inputs(v=2, h=9, w=13, seed=0):
    """Depth in (-1, 40) m with some zeros and tiny values, a random mask, random cameras."""
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(v, h, w, generator=g) * 41.0 - 1.0
    depth[0, 0, :3] = torch.tensor([0.0, 0.05, 0.3])
    mask = torch.rand(v, h, w, generator=g) < 0.6
    mask[0, 0, :3] = True
    return (depth, mask, *random_cameras(v, h, w, seed=seed))


@pytest.mark.parametrize("kappa_rel,kappa_abs,near_min", [(0.1, 0.5, 0.1), (0.0, 2.0, 0.5), (0.3, 0.0, 0.01)])
def test_matches_numpy_reference(device, kappa_rel, kappa_abs, near_min):
    """Every field and the row order equal the per-pixel float64 numpy computation."""
    depth, mask, Ks, viewmats = inputs()
    opts = dict(kappa_rel=kappa_rel, kappa_abs=kappa_abs, near_min=near_min)
    seg = lift_segments(depth.to(device), mask.to(device), Ks.to(device), viewmats.to(device), **opts)
    ref = lift_segments_reference(depth.numpy(), mask.numpy(), Ks.numpy(), viewmats.numpy(), **opts)
    assert seg.count == len(ref["depth"]) > 0
    for name in FIELDS:
        got = getattr(seg, name).cpu().numpy()
        if name in ("view_index", "pixel_index"):
            assert got.dtype == np.int64 and np.array_equal(got, ref[name]), name
        else:
            np.testing.assert_allclose(got, ref[name], rtol=2e-5, atol=2e-5, err_msg=name)
    assert seg.image_size == (9, 13)


def test_camera_frames_match_numpy_inverse(device):
    """K^-1 and the inverted affine viewmat equal numpy's LU inverse, for skewed K and sheared, scaled viewmats."""
    g = torch.Generator().manual_seed(3)
    Ks = torch.eye(3, dtype=torch.float64).repeat(4, 1, 1)
    Ks[:, :2] = torch.rand(4, 2, 3, generator=g, dtype=torch.float64) * 50 + 1
    viewmats = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    viewmats[:, :3] = torch.randn(4, 3, 4, generator=g, dtype=torch.float64)
    viewmats[0, :3, :3] = -torch.eye(3, dtype=torch.float64)  # det -1
    k_inv, rot, trans = camera_frames(Ks.float().to(device), viewmats.float().to(device))
    c2w = np.linalg.inv(viewmats.float().double().numpy())
    np.testing.assert_allclose(k_inv.cpu().numpy(), np.linalg.inv(Ks.float().double().numpy()), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rot.cpu().numpy(), c2w[:, :3, :3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(trans.cpu().numpy(), c2w[:, :3, 3], rtol=1e-5, atol=1e-5)
    assert k_inv.dtype == rot.dtype == trans.dtype == torch.float32

def test_camera_depth_and_pixel(device):
    """In camera space p0/p1 sit at z = t_near/t_far and project back to their pixel centre."""
    depth, mask, Ks, viewmats = inputs(seed=1)
    seg = lift_segments(depth.to(device), mask.to(device), Ks.to(device), viewmats.to(device))
    v = seg.view_index.cpu()
    vm, K = viewmats.double()[v], Ks.double()[v]
    w = seg.image_size[1]
    for point, t in ((seg.p0, seg.t_near), (seg.p1, seg.t_far), (seg.origins + seg.depth[:, None] * seg.dirs,
                                                                 seg.depth)):
        cam = (vm[:, :3, :3] @ point.cpu().double()[:, :, None])[..., 0] + vm[:, :3, 3]
        torch.testing.assert_close(cam[:, 2], t.cpu().double(), rtol=1e-5, atol=1e-4)
        uv = (K @ (cam / cam[:, 2:3])[:, :, None])[..., 0]
        pix = seg.pixel_index.cpu()
        torch.testing.assert_close(uv[:, 0], (pix % w).double() + 0.5, rtol=0, atol=1e-3)
        torch.testing.assert_close(uv[:, 1], (pix // w).double() + 0.5, rtol=0, atol=1e-3)


def test_near_end_stays_in_front_and_invalid_skipped(device):
    """d - Delta below near_min is moved to near_min; depth <= near_min is not lifted."""
    depth, mask, Ks, viewmats = inputs()
    seg = lift_segments(depth.to(device), mask.to(device), Ks.to(device), viewmats.to(device), near_min=0.1)
    lifted = (mask & (depth > 0.1)).sum()
    assert seg.count == int(lifted)
    assert bool((seg.depth > 0.1).all()) and bool((seg.t_near >= 0.1).all())
    first = seg.pixel_index[(seg.view_index == 0)][:1].item()
    assert first == 2  # pixels 0 (depth 0) and 1 (0.05 m) are skipped, pixel 2 (0.3 m) is kept
    assert float(seg.t_near[0]) == pytest.approx(0.1) and float(seg.t_far[0]) == pytest.approx(0.3 + 0.53)


def test_empty_and_full_masks(device):
    """An all-false mask lifts nothing (shapes [0, 3]); all-true lifts every valid pixel."""
    depth, _, Ks, viewmats = inputs()
    args = (Ks.to(device), viewmats.to(device))
    empty = lift_segments(depth.to(device), torch.zeros(depth.shape, dtype=torch.bool, device=device), *args)
    assert empty.count == 0 and empty.p0.shape == (0, 3) and empty.view_index.dtype == torch.int64
    full = lift_segments(depth.to(device), torch.ones(depth.shape, dtype=torch.bool, device=device), *args)
    assert full.count == int((depth > 0.1).sum())


def test_bad_input():
    """NaN depth, wrong dtypes/shapes, bad kappas and singular matrices raise naming the argument."""
    depth, mask, Ks, viewmats = inputs()
    nan_depth = depth.clone()
    nan_depth[1, 2, 3] = float("nan")
    cases = [
        ((nan_depth, mask, Ks, viewmats), {}, ValueError, "depth: contains NaN or inf"),
        ((depth, mask.float(), Ks, viewmats), {}, TypeError, "mask"),
        ((depth, mask[:1], Ks, viewmats), {}, ValueError, "mask"),
        ((depth, mask, Ks[:1], viewmats), {}, ValueError, "Ks"),
        ((depth, mask, Ks, viewmats[:, :3]), {}, ValueError, "viewmats"),
        ((depth, mask, torch.zeros_like(Ks), viewmats), {}, ValueError, "Ks: expected invertible"),
        ((depth, mask, Ks, viewmats * torch.tensor([1.0, 1.0, 0.0, 1.0])[:, None]), {}, ValueError,
         "viewmats: expected invertible"),
        ((depth, mask, Ks.clone().index_fill_(1, torch.tensor([0]), float("inf")), viewmats), {}, ValueError,
         "Ks: contains NaN or inf"),
        ((nan_depth, mask, torch.zeros_like(Ks), viewmats), {}, ValueError, "depth: contains NaN"),  # depth first
        ((depth, mask, Ks, viewmats), {"kappa_rel": -0.1}, ValueError, "kappa_rel"),
        ((depth, mask, Ks, viewmats), {"kappa_rel": 0.0, "kappa_abs": 0.0}, ValueError, "kappa"),
        ((depth, mask, Ks, viewmats), {"near_min": 0.0}, ValueError, "near_min"),
    ]
    for args, kwargs, error, match in cases:
        with pytest.raises(error, match=match):
            lift_segments(*args, **kwargs)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="device"):
            lift_segments(depth.cuda(), mask, Ks, viewmats)


def test_one_host_read_for_the_checks_and_the_count():
    """The value checks (depth, Ks, viewmats) and the segment count come back in one host read (a sync on CUDA)."""
    from focusgs_warp.bench.roofline import Counter, counting

    depth, mask, Ks, viewmats = inputs()
    with Counter() as counter, counting(counter):
        seg = lift_segments(depth, mask, Ks, viewmats)
    assert seg.count == int(((depth > 0.1) & mask).sum()) > 0  # near_min 0.1; lifts what the flags say
    assert sum(counter.syncs.values()) == 1, dict(counter.sync_names)
