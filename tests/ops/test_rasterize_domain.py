"""Out-of-domain inputs to ``rasterize``: rejected by the validating path, culled (a defined result) by the fast one."""

import pytest
import torch

from focusgs_warp.ops import rasterize
from ops.test_rasterize import make_scene

BAD_GAUSSIAN = {
    "nan_mean": ("means", lambda t: t.__setitem__((2, 1), float("nan")), "means: contains NaN or inf"),
    "inf_mean": ("means", lambda t: t.__setitem__((2, 0), float("inf")), "means: contains NaN or inf"),
    "zero_quat": ("quats", lambda t: t.__setitem__(2, 0.0), "quats: contains a zero quaternion"),
    "negative_scale": ("scales", lambda t: t.__setitem__((2, 1), -0.3), "scales: contains negative values"),
    "nan_scale": ("scales", lambda t: t.__setitem__((2, 2), float("nan")), "scales: contains NaN or inf"),
    "opacity_above_1": ("opacities", lambda t: t.__setitem__(2, 1.5), r"opacities: contains values outside \[0, 1\]"),
    "negative_opacity": ("opacities", lambda t: t.__setitem__(2, -0.5), r"opacities: contains values outside \[0, 1\]"),
    "nan_opacity": ("opacities", lambda t: t.__setitem__(2, float("nan")), "opacities: contains NaN or inf"),
}
BAD_VIEW = {
    "fx_zero": ("Ks", lambda t: t.__setitem__((1, 0, 0), 0.0), "Ks: contains fx or fy <= 0"),
    "fy_negative": ("Ks", lambda t: t.__setitem__((1, 1, 1), -5.0), "Ks: contains fx or fy <= 0"),
    "singular_viewmat": ("viewmats", lambda t: t[1, 0, :3].copy_(t[1, 2, :3]), "viewmats: contains a singular rotation"),
    "nan_K": ("Ks", lambda t: t.__setitem__((1, 0, 2), float("nan")), "Ks: contains NaN or inf"),
}


def _broken(scene, name, edit):
    t = scene[name].clone()
    edit(t)
    return {**scene, name: t}


@pytest.mark.parametrize("case", sorted({**BAD_GAUSSIAN, **BAD_VIEW}))
def test_validating_path_rejects_and_names_the_argument(case):
    scene, w, h = make_scene(6)
    name, edit, message = {**BAD_GAUSSIAN, **BAD_VIEW}[case]
    with pytest.raises(ValueError, match=message):
        rasterize(**_broken(scene, name, edit), width=w, height=h)


@pytest.mark.parametrize("case", sorted(k for k in BAD_GAUSSIAN if k != "opacity_above_1"))
def test_fast_path_culls_an_undefined_gaussian(device, case):
    """check_finite=False: the bad Gaussian 2 contributes nothing (as if removed) and gets zero, finite gradients."""
    scene, w, h = make_scene(6, device=device)
    name, edit, _ = BAD_GAUSSIAN[case]
    bad = {k: v.clone().requires_grad_(k in ("means", "quats", "scales", "opacities", "colors"))
           for k, v in _broken(scene, name, edit).items()}
    out = rasterize(**bad, width=w, height=h, check_finite=False)
    keep = [0, 1, 3, 4, 5]
    without = {k: (v[keep] if k in ("means", "quats", "scales", "opacities", "colors") else v) for k, v in scene.items()}
    ref = rasterize(**without, width=w, height=h)
    assert out.radii[:, 2].eq(0).all()
    torch.testing.assert_close(out.rgb, ref.rgb)
    torch.testing.assert_close(out.alpha, ref.alpha)
    (out.rgb.sum() + out.depth.sum()).backward()
    for key in ("means", "quats", "scales", "opacities", "colors"):
        grad = bad[key].grad
        assert torch.isfinite(grad).all(), key
        assert grad[2].eq(0).all(), key


@pytest.mark.parametrize("case", sorted(BAD_VIEW))
def test_fast_path_renders_an_undefined_view_as_background(device, case):
    scene, w, h = make_scene(6, device=device)
    name, edit, _ = BAD_VIEW[case]
    out = rasterize(**_broken(scene, name, edit), width=w, height=h, check_finite=False,
                    background=torch.tensor([0.2, 0.3, 0.4], device=device))
    good = rasterize(**scene, width=w, height=h, background=torch.tensor([0.2, 0.3, 0.4], device=device))
    assert out.alpha[1].eq(0).all() and out.n_intersections[1] == 0
    assert torch.allclose(out.rgb[1], torch.tensor([0.2, 0.3, 0.4], device=device).expand_as(out.rgb[1]))
    torch.testing.assert_close(out.rgb[0], good.rgb[0])


def test_one_nan_mean_no_longer_covers_every_tile():
    scene, w, h = make_scene(6)
    bad = _broken(scene, "means", lambda t: t.__setitem__((0, 0), float("nan")))
    out = rasterize(**bad, width=w, height=h, check_finite=False)
    good = rasterize(**scene, width=w, height=h)
    assert (out.n_intersections <= good.n_intersections).all()
