"""The torch pseudo depths against the numpy model (same draws) and cv2, and the seeded path's statistics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from focusgs_warp.data import pseudo_depth as pd_np
from focusgs_warp.data import pseudo_depth_torch as pd_t


def _depth_maps(views: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """Ground-plane-like depth with sky, a near box and a far wall: real edges and sky, float32 [V, H, W]."""
    rng = np.random.default_rng(seed)
    rows = np.arange(h)[:, None] + 0.5 - h / 2
    out = []
    for _ in range(views):
        d = np.where(rows > 0, 1.5 * 0.55 * w / np.maximum(rows, 1e-3), 0.0) * np.ones((1, w))
        d = np.minimum(np.where(d > 0, d, 80.0), 80.0)
        d[: h // 4] = 0.0  # sky
        x0, y0 = int(rng.integers(0, w // 2)), int(rng.integers(h // 4, h // 2))
        d[y0:, x0:x0 + w // 5] = float(rng.uniform(3, 8))
        out.append(d.astype(np.float32))
    return np.stack(out)


@pytest.mark.parametrize("shape,sigma", [((56, 100), 6.25), ((28, 50), 3.125), ((30, 40), 0.375), ((8, 10), 6.25),
                                         ((57, 101), 1.5)])
def test_gaussian_blur_matches_cv2(device, shape, sigma):
    """BORDER_REFLECT, cv2's kernel-size rule, also when the kernel is wider than the image."""
    img = np.random.default_rng(1).standard_normal((2, *shape)).astype(np.float32)
    ref = np.stack([cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT) for x in img])
    out = pd_t.gaussian_blur(torch.from_numpy(img).to(device), sigma).cpu().numpy()
    np.testing.assert_allclose(out, ref, atol=2e-6, rtol=1e-5)


@pytest.mark.parametrize("sigma", [0.375, 1.0, 1.5, 3.125, 6.25])
def test_kernel_size_rule_matches_cv2_support(sigma):
    """cv2's blur of an impulse is non-zero on exactly ksize pixels per axis; ours has that many taps."""
    img = np.zeros((201, 201), dtype=np.float32)
    img[100, 100] = 1.0
    support = int((cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)[100] != 0).sum())
    assert pd_t.gaussian_kernel1d(sigma).numel() == support


def test_reflect_indices_fold_like_border_reflect():
    """fedcba|abcdef|fedcba, repeated for pads longer than the image."""
    assert pd_t.reflect_indices(3, 4).tolist() == [2, 2, 1, 0, 0, 1, 2, 2, 1, 0, 0]
    for n, pad in ((5, 2), (3, 7), (1, 3)):
        ref = [cv2.borderInterpolate(p, n, cv2.BORDER_REFLECT) for p in range(-pad, n + pad)]
        assert pd_t.reflect_indices(n, pad).tolist() == ref


def test_metric_depth_matches_numpy_on_the_same_draws(device):
    depth = _depth_maps(3, 56, 100)
    rng = np.random.default_rng(7)
    scale = np.exp(rng.normal(0, 0.08, 3))
    field, pixel = rng.standard_normal((2, 3, 56, 100)).astype(np.float32)
    holes = rng.random((3, 56, 100)) < 0.03
    ref = [pd_np.pseudo_metric_depth_from_noise(depth[v], scale=float(scale[v]), field_noise=field[v],
                                                pixel_noise=pixel[v], holes=holes[v]) for v in range(3)]
    t = lambda a: torch.from_numpy(np.asarray(a)).to(device)  # noqa: E731
    pred, conf = pd_t.pseudo_metric_depth_from_noise(t(depth), scale=t(scale).float(), field_noise=t(field),
                                                     pixel_noise=t(pixel), holes=t(holes))
    assert pred.dtype == conf.dtype == torch.float32 and pred.device.type == device.type
    np.testing.assert_allclose(pred.cpu().numpy(), np.stack([r[0] for r in ref]), rtol=2e-5, atol=1e-5)
    np.testing.assert_allclose(conf.cpu().numpy(), np.stack([r[1] for r in ref]), rtol=2e-5, atol=1e-6)
    assert (pred.cpu().numpy()[holes] == 0).all()


def test_disparity_and_relative_depth_match_numpy(device):
    depth = _depth_maps(4, 28, 50, seed=2)
    depth[3] = 0.0  # an all-sky view: disparity all zeros
    gain, shift = np.array([8.5, 11.0, 9.9, 10.0]), np.array([0.0, 0.01, 0.049, 0.02])
    ref = np.stack([pd_np.relative_disparity_from_draws(depth[v], gain=gain[v], shift=shift[v]) for v in range(4)])
    t = lambda a: torch.from_numpy(np.asarray(a)).to(device)  # noqa: E731
    disp = pd_t.relative_disparity_from_draws(t(depth), gain=t(gain).float(), shift=t(shift).float())
    np.testing.assert_allclose(disp.cpu().numpy(), ref, rtol=2e-5, atol=1e-6)
    assert (disp[3] == 0).all()
    rel = pd_t.relative_depth_from_disparity(disp[:3])
    ref_rel = np.stack([pd_np.relative_depth_from_disparity(d) for d in disp[:3].cpu().numpy()])
    np.testing.assert_allclose(rel.cpu().numpy(), ref_rel, atol=1e-6)
    with pytest.raises(ValueError, match="disparity"):
        pd_t.relative_depth_from_disparity(disp)  # the all-sky view


def test_ellipses_cover_what_cv2_draws():
    """Analytic rasterisation vs cv2.ellipse's polygon fill for the same parameters: the same area on
    average, mean IoU > 0.9, and IoU > 0.75 for every ellipse with half axes >= 3 px."""
    rng = np.random.default_rng(3)
    ious, ours, theirs = [], 0, 0
    for _ in range(60):
        h, w = 56, 100
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        a, b = int(rng.integers(1, 12)), int(rng.integers(1, 12))
        angle = float(rng.uniform(0, 180))
        ref = np.zeros((h, w), np.uint8)
        cv2.ellipse(ref, (cx, cy), (a, b), angle, 0, 360, 1, -1)
        out = pd_t.ellipse_mask(h, w, centres=torch.tensor([[[cx, cy]]]), axes=torch.tensor([[[a, b]]]),
                                angles_deg=torch.tensor([[angle]]), active=torch.tensor([[True]]))[0].numpy()
        ref = ref.astype(bool)
        iou = (out & ref).sum() / (out | ref).sum()
        ious.append(iou)
        ours, theirs = ours + out.sum(), theirs + ref.sum()
        if min(a, b) >= 3:
            assert iou > 0.75, (cx, cy, a, b, angle, iou)
    assert np.mean(ious) > 0.9 and 0.93 < ours / theirs < 1.07


def test_seeded_path_statistics_and_determinism(device):
    """Per-view scale spread ~ scale_sigma, holes ~ hole_fraction with zero confidence, sky conf 0.05,
    confidence in [0, 1]; same seed -> identical, other seed -> different."""
    depth = torch.from_numpy(_depth_maps(64, 56, 100, seed=5)).to(device)
    gen = lambda s: torch.Generator(device=device).manual_seed(s)  # noqa: E731
    pred, conf = pd_t.pseudo_metric_depth(depth, generator=gen(0))
    again = pd_t.pseudo_metric_depth(depth, generator=gen(0))
    other = pd_t.pseudo_metric_depth(depth, generator=gen(1))
    assert torch.equal(pred, again[0]) and torch.equal(conf, again[1]) and not torch.equal(pred, other[0])
    holes = pred == 0
    frac = holes.float().mean(dim=(1, 2))
    assert 0.01 < float(frac.mean()) < 0.03 and float(frac.min()) > 0
    assert (conf[holes] == 0).all() and float(conf.min()) >= 0 and float(conf.max()) <= 0.95
    sky = (depth == 0) & ~holes
    assert torch.allclose(conf[sky], torch.tensor(0.05, device=device)) and (pred[sky] == 200.0).all()
    ok = (depth > 0) & ~holes
    log_scale = torch.stack([torch.log(pred[v][ok[v]] / depth[v][ok[v]]).median() for v in range(64)])
    assert 0.05 < float(log_scale.std()) < 0.12 and abs(float(log_scale.mean())) < 0.04
    # the numpy model's seeded path on the same maps: the same hole share and scale spread
    rng = np.random.default_rng(0)
    ref = [pd_np.pseudo_metric_depth(d, rng)[0] for d in depth.cpu().numpy()]
    ref_holes = np.mean([(r == 0).mean() for r in ref])
    assert abs(float(frac.mean()) / ref_holes - 1) < 0.25, (float(frac.mean()), ref_holes)
    d_np = depth.cpu().numpy()
    ref_scale = [np.median(np.log(r[(d > 0) & (r > 0)] / d[(d > 0) & (r > 0)])) for r, d in zip(ref, d_np)]
    assert 0.05 < float(np.std(ref_scale)) < 0.12
    disp = pd_t.pseudo_relative_disparity(depth, generator=gen(2))
    peak = disp.amax(dim=(1, 2))
    assert float(peak.min()) >= 8.0 and float(peak.max()) <= 12.5 and (disp[depth == 0] == 0).all()


def test_bad_inputs_name_the_argument():
    depth = torch.ones(2, 8, 10)
    with pytest.raises(ValueError, match="depth_gt"):
        pd_t.pseudo_metric_depth(torch.ones(8, 10), generator=torch.Generator())
    with pytest.raises(TypeError, match="depth_gt"):
        pd_t.pseudo_metric_depth(np.ones((2, 8, 10)), generator=torch.Generator())
    with pytest.raises(TypeError, match="generator"):
        pd_t.pseudo_metric_depth(depth, generator=0)
    with pytest.raises(ValueError, match="hole_fraction"):
        pd_t.pseudo_metric_depth(depth, generator=torch.Generator(), hole_fraction=-1.0)
    with pytest.raises(ValueError, match="field_noise"):
        pd_t.pseudo_metric_depth_from_noise(depth, scale=torch.ones(2), field_noise=torch.ones(2, 8, 9),
                                            pixel_noise=torch.ones(2, 8, 10), holes=torch.zeros(2, 8, 10))
    with pytest.raises(ValueError, match="sigma"):
        pd_t.gaussian_blur(depth, 0.0)
