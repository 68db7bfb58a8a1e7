"""Tests for focusgs_warp.ops.rasterize against the brute-force torch reference."""

import contextlib

import pytest
import torch

from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.ops import rasterize
from focusgs_warp.reference import rasterize as ref

ARGS = ("means", "quats", "scales", "opacities", "colors")


def make_scene(n, *, views=2, width=40, height=33, dtype=torch.float32, device="cpu", seed=0, spread=2.0):
    """Random Gaussians in front of a small rig of cameras looking at (0, 8, 0)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([spread, spread, 1.0], dtype=dtype)
    means = means + torch.tensor([0.0, 8.0, 0.0], dtype=dtype)
    scene = dict(
        means=means,
        quats=torch.randn(n, 4, generator=g, dtype=dtype),
        scales=torch.rand(n, 3, generator=g, dtype=dtype) * 0.4 + 0.05,
        opacities=torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05,
        colors=torch.rand(n, 3, generator=g, dtype=dtype),
    )
    eyes = [(0.0, 0.0, 0.0), (3.0, 0.5, 1.0), (-2.0, 1.0, -0.5)][:views]
    viewmats = torch.stack([look_at_viewmat(e, (0.0, 8.0, 0.0), dtype=dtype) for e in eyes])
    K = torch.tensor([[30.0, 0.0, width / 2 + 0.3], [0.0, 31.0, height / 2 - 0.4], [0.0, 0.0, 1.0]], dtype=dtype)
    scene.update(viewmats=viewmats, Ks=K.repeat(views, 1, 1))
    return {k: v.to(device) for k, v in scene.items()}, width, height


def render_both(scene, width, height, **kw):
    out = rasterize(**scene, width=width, height=height, **kw)
    rgb, depth, alpha = ref.rasterize(**scene, width=width, height=height, **kw)
    return out, (rgb, depth, alpha)


def test_forward_parity_random_scene(device):
    """RGB, depth and alpha match the reference to well under 1e-4 on a random scene."""
    scene, w, h = make_scene(80, views=3, device=device)
    bg = torch.tensor([0.2, 0.5, 0.9], device=device)
    out, (rgb, depth, alpha) = render_both(scene, w, h, background=bg)
    assert out.rgb.shape == (3, h, w, 3) and out.depth.shape == (3, h, w) and out.alpha.shape == (3, h, w)
    assert (out.rgb - rgb).abs().max() < 2e-5
    assert (out.alpha - alpha).abs().max() < 2e-5
    # depth is ~8 m, so compare it relative to the depth scale
    assert (out.depth - depth).abs().max() < 1e-4 * depth.abs().max()
    assert out.alpha.max() > 0.5, "scene should be visible"
    torch.testing.assert_close(out.expected_depth, out.depth / out.alpha.clamp_min(1e-10))


def _backward(fn, scene, cot):
    params = {k: scene[k].clone().requires_grad_(True) for k in ARGS}
    rgb, depth, alpha = fn({**scene, **params})
    loss = (rgb * cot[0]).sum() + (depth * cot[1]).sum() + (alpha * cot[2]).sum()
    loss.backward()
    return {k: params[k].grad for k in ARGS}


def test_backward_parity_random_cotangents(device):
    """Gradients for means, quats, scales, opacities, colours match autograd through the reference."""
    scene, w, h = make_scene(60, views=2, device=device, seed=3)
    g = torch.Generator().manual_seed(1)
    cot = [torch.randn(2, h, w, 3, generator=g), torch.randn(2, h, w, generator=g), torch.randn(2, h, w, generator=g)]
    cot = [c.to(device) for c in cot]

    def ours(s):
        o = rasterize(**s, width=w, height=h)
        return o.rgb, o.depth, o.alpha

    got = _backward(ours, scene, cot)
    want = _backward(lambda s: ref.rasterize(**s, width=w, height=h), scene, cot)
    for k in ARGS:
        rel = (got[k] - want[k]).norm() / want[k].norm()
        assert rel < 1e-3, f"{k}: relative error {rel:.2e}"


def test_gradcheck_float64_tiny_scene(device):
    """torch.autograd.gradcheck in float64 on three Gaussians, with background and all outputs."""
    scene, w, h = make_scene(3, views=1, width=12, height=10, dtype=torch.float64, device=device, seed=5, spread=0.5)
    scene["opacities"] = torch.tensor([0.5, 0.6, 0.7], dtype=torch.float64, device=device)
    scene["scales"] = scene["scales"] + 0.3
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, device=device, requires_grad=True)
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in ARGS) + (bg,)

    def fn(means, quats, scales, opacities, colors, background):
        o = rasterize(means, quats, scales, opacities, colors, scene["viewmats"], scene["Ks"], w, h,
                      background=background)
        return o.rgb, o.depth, o.alpha

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_no_gaussians_gives_background(device):
    """N = 0 renders the background with zero alpha and depth."""
    scene, w, h = make_scene(0, views=2, device=device)
    bg = torch.tensor([0.3, 0.2, 0.1], device=device)
    out = rasterize(**scene, width=w, height=h, background=bg)
    torch.testing.assert_close(out.rgb, bg.expand(2, h, w, 3))
    assert out.alpha.abs().max() == 0 and out.depth.abs().max() == 0
    assert out.n_intersections.tolist() == [0, 0]


def test_all_behind_camera_is_culled_with_zero_gradients(device):
    """Gaussians behind every camera draw nothing and get zero gradients."""
    scene, w, h = make_scene(20, views=1, device=device)
    scene["means"] = scene["means"] * torch.tensor([1.0, -1.0, 1.0], device=device)  # y -> -8: behind
    params = {k: scene[k].clone().requires_grad_(True) for k in ARGS}
    out = rasterize(**{**scene, **params}, width=w, height=h)
    assert out.alpha.abs().max() == 0
    assert (out.radii == 0).all()
    (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
    for k in ARGS:
        assert params[k].grad.abs().max() == 0, k


@pytest.mark.parametrize("size", [(15, 15), (16, 16), (17, 17), (1, 1), (33, 17)])
def test_image_sizes_at_tile_boundaries(device, size):
    """Sizes around the 16-pixel tile (and 1x1) match the reference."""
    w, h = size
    scene, _, _ = make_scene(40, views=1, width=w, height=h, device=device, seed=7)
    scene["Ks"][:, 0, 0] = scene["Ks"][:, 1, 1] = 2.0 * max(w, h)
    out, (rgb, depth, alpha) = render_both(scene, w, h)
    assert (out.rgb - rgb).abs().max() < 2e-5
    assert (out.alpha - alpha).abs().max() < 2e-5


def test_gaussians_on_tile_borders(device):
    """Small Gaussians centred exactly on tile edges and corners are binned into every tile they touch."""
    w = h = 48
    xs = torch.tensor([16.0, 32.0, 16.0, 0.0, 48.0, 31.5, 16.5])
    ys = torch.tensor([16.0, 16.0, 32.0, 24.0, 47.9, 32.0, 15.5])
    z = torch.linspace(5.0, 6.0, len(xs))
    f = 40.0
    cam = torch.stack([(xs - w / 2) * z / f, (ys - h / 2) * z / f, z], -1)
    n = len(xs)
    scene = dict(means=cam, quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                 scales=torch.full((n, 3), 0.2), opacities=torch.full((n,), 0.9), colors=torch.rand(n, 3),
                 viewmats=torch.eye(4)[None], Ks=torch.tensor([[[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]]))
    scene = {k: v.to(device) for k, v in scene.items()}
    out, (rgb, depth, alpha) = render_both(scene, w, h)
    assert (out.rgb - rgb).abs().max() < 2e-5
    assert (out.alpha - alpha).abs().max() < 2e-5
    assert out.n_intersections.item() >= 4 * 3  # the three corner Gaussians span four tiles each


def test_huge_and_tiny_scales(device):
    """A Gaussian larger than the image and sub-pixel ones (low-pass dominated) match the reference."""
    scene, w, h = make_scene(30, views=1, device=device, seed=11)
    scene["scales"][0] = torch.tensor([40.0, 30.0, 50.0], device=device)
    scene["opacities"][0] = 0.3
    scene["scales"][1:10] = 1e-4
    out, (rgb, depth, alpha) = render_both(scene, w, h)
    assert (out.rgb - rgb).abs().max() < 2e-5
    assert (out.alpha - alpha).abs().max() < 2e-5
    assert (out.radii[0, 1:10] > 0).any(), "tiny Gaussians are still drawn (eps2d low-pass)"


def test_gaussian_ranges_render_subsets_in_one_call(device):
    """Ranges [(0, N), (k, N)] equal separate renders of the full set and of its tail."""
    scene, w, h = make_scene(50, views=2, device=device, seed=2)
    k = 35
    out = rasterize(**scene, width=w, height=h, gaussian_ranges=[(0, 50), (k, 50)])
    assert out.rgb.shape == (2, 2, h, w, 3) and out.n_intersections.shape == (2, 2)
    full = rasterize(**scene, width=w, height=h)
    tail = rasterize(**{n: (t[k:] if n in ARGS else t) for n, t in scene.items()}, width=w, height=h)
    torch.testing.assert_close(out.rgb[0], full.rgb)
    torch.testing.assert_close(out.rgb[1], tail.rgb)
    torch.testing.assert_close(out.depth[1], tail.depth)


def test_means2d_gradient_is_exposed(device):
    """means2d.retain_grad() gives the screen-space gradient (pixels) that densification uses."""
    scene, w, h = make_scene(20, views=1, device=device)
    params = {k: scene[k].clone().requires_grad_(True) for k in ARGS}
    out = rasterize(**{**scene, **params}, width=w, height=h)
    out.means2d.retain_grad()
    out.rgb.sum().backward()
    assert out.means2d.grad.shape == (1, 20, 2)
    assert out.means2d.grad.abs().sum() > 0


def test_float64_forward_matches_float32(device):
    """The float64 kernels render the same image as the float32 ones."""
    scene, w, h = make_scene(40, views=1, device=device)
    o32 = rasterize(**scene, width=w, height=h)
    o64 = rasterize(**{k: v.double() for k, v in scene.items()}, width=w, height=h)
    assert o64.rgb.dtype == torch.float64
    assert (o64.rgb.float() - o32.rgb).abs().max() < 1e-5


def _elongated_scene(device, *, dtype=torch.float32):
    """Needle-like Gaussians (one long axis) at random rotations over a 5 x 4 tile image: their extent
    boxes hold many tiles that the thin ellipses never reach."""
    scene, w, h = make_scene(30, views=2, width=72, height=60, dtype=dtype, device=device, seed=13)
    g = torch.Generator().manual_seed(4)
    needle = torch.tensor([3.0, 0.03, 0.03], dtype=dtype) * (torch.rand(30, 1, generator=g, dtype=dtype) + 0.5)
    scene["scales"] = needle.to(device)
    return scene, w, h


def _render_and_grads(scene, w, h, cot, **kw):
    params = {k: scene[k].clone().requires_grad_(True) for k in ARGS}
    out = rasterize(**{**scene, **params}, width=w, height=h, **kw)
    ((out.rgb * cot[0]).sum() + (out.depth * cot[1]).sum() + (out.alpha * cot[2]).sum()).backward()
    return out, {k: params[k].grad for k in ARGS}


def _float32_noise(scene, w, h, cot, grads32):
    """Per argument, 4x the largest difference between the float32 gradients ``grads32`` and the same render's
    float64 gradients, plus 1e-7 of the largest float64 entry: a bound on what float32 arithmetic gets wrong on
    this scene (summation order included), so a box/ellipse gap within it is float32 noise."""
    _, grads64 = _render_and_grads({k: t.double() for k, t in scene.items()}, w, h, [c.double() for c in cot])
    return {k: 4.0 * float((grads32[k].double() - grads64[k]).abs().max()) + 1e-7 * float(grads64[k].abs().max())
            for k in ARGS}


@pytest.mark.parametrize("make", [make_scene, _elongated_scene], ids=["random", "elongated"])
def test_box_tile_test_renders_the_same_with_more_intersections(device, make):
    """tile_test="box" (every tile of the extent box) gives the ellipse test's rgb, depth, alpha and gradients:
    the tiles the ellipse test drops are ones where compositing skips every pixel. It makes at least as many
    intersections per image, and strictly more in total on needle-like rotated Gaussians. Exact on CPU. On CUDA
    the gradients' float atomics run in another order, so each gradient may differ by a few times the float32
    error that the same render shows against float64. The tolerance used before, 1e-5 of the largest entry,
    failed on the needle scene's quats on an H100 (2026-12-21): there float32 alone is off from float64 by up to
    0.35 % of the largest quats entry and 0.9 % of the largest scales entry (CPU), thin needles making badly
    conditioned covariances."""
    scene, w, h = make(device) if make is _elongated_scene else make(40, views=2, device=device, seed=9)
    g = torch.Generator().manual_seed(2)
    v = scene["viewmats"].shape[0]
    cot = [torch.randn(v, h, w, 3, generator=g).to(device), torch.randn(v, h, w, generator=g).to(device),
           torch.randn(v, h, w, generator=g).to(device)]
    ell, ell_grads = _render_and_grads(scene, w, h, cot)
    box, box_grads = _render_and_grads(scene, w, h, cot, tile_test="box")
    assert ell.alpha.max() > 0.3, "scene should be visible"
    exact = device.type == "cpu"
    for name in ("rgb", "depth", "alpha"):
        tol = 0.0 if exact else 1e-6
        torch.testing.assert_close(getattr(box, name), getattr(ell, name), rtol=tol, atol=tol, msg=name)
    tols = dict.fromkeys(ARGS, 0.0) if exact else _float32_noise(scene, w, h, cot, ell_grads)
    for k in ARGS:
        torch.testing.assert_close(box_grads[k], ell_grads[k], rtol=0.0, atol=tols[k],
                                   msg=lambda m, k=k: f"{k} (atol {tols[k]:.3g}): {m}")
    assert (box.n_intersections >= ell.n_intersections).all()
    if make is _elongated_scene:
        assert box.n_intersections.sum() > 1.3 * ell.n_intersections.sum(), \
            (box.n_intersections.tolist(), ell.n_intersections.tolist())
    assert rasterize(**scene, width=w, height=h, tile_test="ellipse").n_intersections.equal(ell.n_intersections)


def test_box_tile_test_matches_the_reference_float64(device):
    """The box variant also matches the brute-force reference (no binning) on the needle scene, in float64."""
    scene, w, h = _elongated_scene(device, dtype=torch.float64)
    out, (rgb, depth, alpha) = render_both(scene, w, h)
    box = rasterize(**scene, width=w, height=h, tile_test="box")
    assert (box.rgb - rgb).abs().max() < 1e-9 and (box.alpha - alpha).abs().max() < 1e-9
    assert (box.depth - depth).abs().max() < 1e-9 * depth.abs().max()
    assert box.n_intersections.sum() > out.n_intersections.sum()


def test_stage_hook_wraps_each_forward_step(device):
    """``stage(name)`` is entered once per step, in pipeline order, and does not change the render."""
    scene, w, h = make_scene(10, views=1, device=device)
    seen = []

    @contextlib.contextmanager
    def stage(name):
        seen.append(name)
        yield

    out = rasterize(**scene, width=w, height=h, stage=stage)
    assert seen == ["project", "bin", "composite"]
    torch.testing.assert_close(out.rgb, rasterize(**scene, width=w, height=h).rgb, rtol=0, atol=0)


def test_bad_inputs_raise_clear_errors():
    """Shape, dtype, device, value and option errors name the argument."""
    scene, w, h = make_scene(5, views=1)
    bad = dict(scene, quats=scene["quats"][:, :3])
    with pytest.raises(ValueError, match=r"quats: expected shape \[N, 4\]"):
        rasterize(**bad, width=w, height=h)
    with pytest.raises(ValueError, match="scales: expected shape .* N=5"):
        rasterize(**dict(scene, scales=scene["scales"][:4]), width=w, height=h)
    with pytest.raises(TypeError, match="one dtype"):
        rasterize(**dict(scene, colors=scene["colors"].double()), width=w, height=h)
    with pytest.raises(TypeError, match="means: expected dtype float32 or float64"):
        rasterize(**dict(scene, means=scene["means"].half()), width=w, height=h)
    nan = scene["means"].clone()
    nan[2, 1] = float("nan")
    with pytest.raises(ValueError, match="means: contains NaN or inf"):
        rasterize(**dict(scene, means=nan), width=w, height=h)
    inf = scene["opacities"].clone()
    inf[0] = float("inf")
    with pytest.raises(ValueError, match="opacities: contains NaN or inf"):
        rasterize(**dict(scene, opacities=inf), width=w, height=h)
    with pytest.raises(ValueError, match="one device"):
        rasterize(**dict(scene, Ks=scene["Ks"].to("meta")), width=w, height=h, check_finite=False)
    with pytest.raises(ValueError, match="width: expected an int >= 1"):
        rasterize(**scene, width=0, height=h)
    with pytest.raises(ValueError, match="near_plane"):
        rasterize(**scene, width=w, height=h, near_plane=-1.0)
    with pytest.raises(ValueError, match=r"gaussian_ranges\[0\]"):
        rasterize(**scene, width=w, height=h, gaussian_ranges=[(0, 6)])
    with pytest.raises(ValueError, match="background: expected shape"):
        rasterize(**scene, width=w, height=h, background=torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"tile_test: expected one of \['ellipse', 'box'\], got 'circle'"):
        rasterize(**scene, width=w, height=h, tile_test="circle")
