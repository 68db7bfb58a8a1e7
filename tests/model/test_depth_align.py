"""Per-view pseudo-depth scale alignment (focusgs_warp/model/depth_align.py) on the nuScenes rig inside a box.

The reference is analytic: the rig's six cameras at their calibrated poses inside an axis-aligned box room, the
true camera-z depth of every pixel the distance along its ray to the first wall (a ray from inside a box leaves
it through the nearest plane ahead). Each view's depth is then scaled by a known factor; alignment must undo the
factors up to one common scale.
"""

import math

import numpy as np
import pytest
import torch

from focusgs_warp.data.rig import camera_viewmats, nuscenes_rig
from focusgs_warp.geometry import pixel_rays
from focusgs_warp.model.depth_align import align_depth_scales, pair_log_offsets, solve_log_scales
from focusgs_warp.model.pixel_branch import PixelBranch, PixelBranchConfig

BOX_LO = (-14.0, -9.0, -1.0)  # the room in the ego frame [m]; the cameras sit ~1.5 m above its floor
BOX_HI = (22.0, 11.0, 7.0)


def box_scene(height=112, width=200):
    """(depth [6, H, W] float64, Ks [6, 3, 3], viewmats [6, 4, 4]) of the rig inside the box (ego = world)."""
    rig = nuscenes_rig((height, width))
    Ks = torch.tensor(rig.Ks, dtype=torch.float64)
    viewmats = torch.tensor(camera_viewmats(rig, np.eye(4)), dtype=torch.float64)
    origins, dirs = pixel_rays(Ks, viewmats, height, width)
    ts = []
    for axis in range(3):
        for plane in (BOX_LO[axis], BOX_HI[axis]):
            comp = dirs[..., axis]
            t = (plane - origins[..., axis]) / torch.where(comp.abs() > 1e-12, comp, torch.full_like(comp, 1e-12))
            ts.append(torch.where(t > 0, t, torch.full_like(t, math.inf)))
    depth = torch.stack(ts).amin(0)  # dirs have unit camera z, so the ray parameter is the camera-z depth
    assert torch.isfinite(depth).all()
    return depth, Ks, viewmats


def test_the_true_depths_agree_across_views():
    depth, Ks, viewmats = box_scene()
    median, count = pair_log_offsets(depth, Ks, viewmats, depth_range=(0.5, 100.0), stride=2, max_log_error=0.5)
    assert (count > 100).sum() >= 10  # every camera overlaps its neighbours (the back camera barely)
    assert median.abs().max() < 0.01  # nearest-pixel lookup only


def test_known_per_view_scales_are_undone_up_to_a_common_scale():
    depth, Ks, viewmats = box_scene()
    s = torch.tensor([0.10, -0.07, 0.03, -0.12, 0.06, 0.0], dtype=torch.float64)
    scaled = depth * torch.exp(s)[:, None, None]
    aligned, t = align_depth_scales(scaled, Ks, viewmats)
    left = s + t  # each view's remaining log scale error
    assert abs(float(t.sum())) < 1e-9  # the gauge: the mean correction is 0
    assert (left - left.mean()).abs().max() < 3e-3, left
    assert torch.allclose(aligned, scaled * torch.exp(t)[:, None, None])
    # the views' disagreement before, for scale: the test above is not passed by doing nothing
    assert (s - s.mean()).abs().max() > 0.1


def test_bf16_autocast_changes_nothing():
    depth, Ks, viewmats = box_scene()
    scaled = (depth * torch.exp(torch.linspace(-0.1, 0.1, 6, dtype=torch.float64))[:, None, None]).float()
    Ks, viewmats = Ks.float(), viewmats.float()
    plain = align_depth_scales(scaled, Ks, viewmats)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        mixed = align_depth_scales(scaled, Ks, viewmats)
    assert torch.equal(plain[1], mixed[1]) and torch.equal(plain[0], mixed[0])


def test_one_iteration_leaves_more_error_than_three():
    depth, Ks, viewmats = box_scene()
    s = torch.tensor([0.15, -0.15, 0.15, -0.15, 0.15, -0.15], dtype=torch.float64)
    scaled = depth * torch.exp(s)[:, None, None]
    err = []
    for iterations in (1, 3):
        left = s + align_depth_scales(scaled, Ks, viewmats, iterations=iterations)[1]
        err.append(float((left - left.mean()).abs().max()))
    assert err[1] < err[0] and err[1] < 3e-3, err


def test_views_without_overlap_are_left_alone():
    depth, Ks, viewmats = box_scene()
    aligned, t = align_depth_scales(depth[:1] * 1.2, Ks[:1], viewmats[:1])
    assert torch.equal(t, torch.zeros(1, dtype=torch.float64))
    assert torch.equal(aligned, depth[:1] * 1.2)


def test_holes_and_sky_are_scaled_but_never_matched():
    depth, Ks, viewmats = box_scene()
    s = torch.tensor([0.08, -0.05, 0.0, 0.04, -0.09, 0.02], dtype=torch.float64)
    scaled = depth * torch.exp(s)[:, None, None]
    scaled[:, :10] = 200.0  # a sky band beyond the range
    scaled[:, 30:34, 40:60] = 0.0  # a hole
    aligned, t = align_depth_scales(scaled, Ks, viewmats)
    left = s + t
    assert (left - left.mean()).abs().max() < 3e-3
    assert (aligned[:, 30:34, 40:60] == 0).all()


def test_solve_log_scales_reads_the_sign_of_a_pair():
    median = torch.zeros(3, 3, dtype=torch.float64)
    count = torch.zeros(3, 3, dtype=torch.int64)
    median[0, 1], count[0, 1] = 0.2, 1000  # view 0's points land 0.2 (log) behind view 1's surface
    median[1, 0], count[1, 0] = -0.2, 1000
    t = solve_log_scales(median, count, min_pixels=100)
    assert torch.allclose(t, torch.tensor([-0.1, 0.1, 0.0], dtype=torch.float64))
    assert torch.equal(solve_log_scales(median, count, min_pixels=2000), torch.zeros(3, dtype=torch.float64))


def _lstsq_reference(median, count, min_pixels):
    """The least squares of the docstring written out row by row, solved by numpy's SVD (minimum norm)."""
    v = median.shape[0]
    rows, rhs = [], []
    for a in range(v):
        for b in range(v):
            if a != b and count[a, b] >= min_pixels:
                w = float(count[a, b]) ** 0.5
                row = np.zeros(v)
                row[a], row[b] = w, -w
                rows.append(row)
                rhs.append(-w * float(median[a, b]))
    linked = sorted({i for r in rows for i in np.flatnonzero(r)})
    gauge = np.zeros(v)
    gauge[linked] = 1e3
    A = np.array(rows + [gauge])[:, linked]
    t = np.zeros(v)
    t[linked] = np.linalg.lstsq(A, np.array(rhs + [0.0]), rcond=None)[0]
    return t


@pytest.mark.parametrize("split", [False, True])
def test_solve_log_scales_matches_a_row_by_row_least_squares(split):
    """Inconsistent pair medians (noise), one view without enough matches; with ``split`` the rig falls into two
    groups with no pair between them (the minimum-norm answer, as numpy's SVD gives)."""
    g = torch.Generator().manual_seed(3)
    v = 6
    median = torch.randn(v, v, generator=g, dtype=torch.float64) * 0.05
    count = torch.randint(150, 3000, (v, v), generator=g)
    count[5, :] = count[:, 5] = 40  # view 5: below min_pixels everywhere
    if split:
        for a in (0, 1):
            for b in (2, 3, 4):
                count[a, b] = count[b, a] = 0
    t = solve_log_scales(median, count, min_pixels=100)
    ref = _lstsq_reference(median.numpy(), count.numpy(), 100)
    assert t.dtype == torch.float64 and t[5] == 0
    np.testing.assert_allclose(t.numpy(), ref, atol=1e-6 if split else 1e-9)  # split: a ridge picks the offset
    assert np.abs(ref).max() > 0.01  # not passed by returning zeros


@pytest.mark.parametrize("kwargs, match", [
    ({"depth_range": (5.0, 1.0)}, "depth_range"),
    ({"stride": 0}, "stride"),
    ({"iterations": 0}, "iterations"),
    ({"max_log_error": 0.0}, "max_log_error"),
])
def test_bad_arguments_are_named(kwargs, match):
    depth, Ks, viewmats = box_scene(28, 50)
    with pytest.raises(ValueError, match=match):
        align_depth_scales(depth, Ks, viewmats, **kwargs)
    with pytest.raises(ValueError, match="Ks"):
        align_depth_scales(depth, Ks[:3], viewmats)


def test_config_needs_depth_init():
    with pytest.raises(ValueError, match="depth_align"):
        PixelBranchConfig(use_depth_init=False, depth_align=True)


def test_the_pixel_branch_places_gaussians_at_the_aligned_depth():
    torch.manual_seed(0)
    h, w = 56, 100
    depth, Ks, viewmats = box_scene(h, w)
    s = torch.tensor([0.10, -0.07, 0.03, -0.12, 0.06, 0.0], dtype=torch.float64)
    pseudo = (depth * torch.exp(s)[:, None, None]).float()
    Ks, viewmats = Ks.float(), viewmats.float()
    cfg = dict(in_channels=8, channels=8, unet_channels=(16, 16), attn_sr_ratios=(0, 0), num_heads=2, norm_groups=4)
    features = torch.randn(6, 8, h // 4, w // 4)
    out, read = {}, {}
    for align in (False, True):
        branch = PixelBranch(PixelBranchConfig(**cfg, depth_align=align)).eval()
        torch.manual_seed(1)
        branch.load_state_dict(PixelBranch(PixelBranchConfig(**cfg)).state_dict())
        with torch.no_grad():
            res = branch(features, Ks=Ks, viewmats=viewmats, height=h, width=w, pseudo_depth=pseudo)
        out[align], read[align] = res.depth, res.pseudo_depth
    assert torch.equal(out[False], pseudo) and torch.equal(read[False], pseudo)
    expected = align_depth_scales(pseudo, Ks, viewmats)[0]
    assert torch.allclose(out[True], expected) and torch.allclose(read[True], expected)
    log_err = torch.log(out[True].double() / depth).median(-1).values.median(-1).values
    assert (log_err - log_err.mean()).abs().max() < 1e-2  # from 0.12 (coarser pixels than above)
