"""project_key_points_warp against its torch twin gaussian_key_points + project_to_unit: values, mask, gradients,
dtypes, autocast, edges, bad input."""

from __future__ import annotations

import pytest
import torch
import warp as wp

from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.model.deformable_attention import fixed_offsets, gaussian_key_points, project_to_unit
from focusgs_warp.ops.key_points import KeyPointProjection, project_key_points_warp

IMAGE = (30, 40)  # H, W pixels
EPS = 1e-5
FIX = 0.45


def _cameras(dtype, device, V=3):
    """Two cameras looking at the origin from outside, one among the queries (some points behind it)."""
    poses = [((4.0, 0.0, 0.5), (0.0, 0.0, 0.0)), ((0.0, 4.0, 0.0), (0.0, 0.0, 0.0)), ((0.3, -0.2, 0.1), (-1.0, 0, 0))]
    vm = torch.stack([look_at_viewmat(e, t, dtype=torch.float64) for e, t in poses[:V]])
    Ks = torch.tensor([[30.0, 0, 20.0], [0, 28.0, 15.0], [0, 0, 1]], dtype=torch.float64).repeat(V, 1, 1)
    return Ks.to(device, dtype), vm.to(device, dtype)


def _queries(Q, n_learned, dtype, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(Q, 3, generator=g, dtype=torch.float64) * 2 - 1
    scales = torch.rand(Q, 3, generator=g, dtype=torch.float64) * 0.4 + 0.1
    if Q:
        scales[0] = 3.0  # key points that leave the images
    quats = torch.randn(Q, 4, generator=g, dtype=torch.float64) * (torch.rand(Q, 1, generator=g) * 2 + 0.3)
    learned = (torch.rand(Q, n_learned, 3, generator=g, dtype=torch.float64) - 0.5) * 6.0 if n_learned else None
    return [None if t is None else t.to(device, dtype) for t in (means, scales, quats, learned)]


def _torch_path(means, scales, quats, learned, Ks, viewmats, image_size=IMAGE):
    local = fixed_offsets(FIX, dtype=means.dtype, device=means.device)[None].expand(means.shape[0], 7, 3)
    if learned is not None:
        local = torch.cat([local, learned], 1)
    return project_to_unit(gaussian_key_points(means, scales, quats, local), Ks, viewmats, image_size=image_size,
                           eps=EPS)


def _warp_path(means, scales, quats, learned, Ks, viewmats, image_size=IMAGE):
    return project_key_points_warp(means, scales, quats, learned, Ks, viewmats, fix_scale=FIX, image_size=image_size,
                                   eps=EPS)


def _run(fn, queries, cams, cot):
    leaves = [None if t is None else t.detach().clone().requires_grad_(True) for t in queries]
    uvn, mask = fn(*leaves, *cams)
    used = [t for t in leaves if t is not None]
    return uvn, mask, torch.autograd.grad(uvn, used, cot)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("Q,V,n_learned", [(6, 3, 2), (11, 2, 0), (1, 1, 6)])
def test_values_mask_and_gradients_equal_the_torch_path(device, dtype, Q, V, n_learned):
    """uvn, mask and the gradients of means, scales, quats and learned offsets equal the torch path's, points behind
    the camera (divided by eps, no depth gradient) and outside the images included."""
    queries = _queries(Q, n_learned, dtype, device, seed=Q)
    cams = _cameras(dtype, device, V)
    cot = torch.randn(V, Q, 7 + n_learned, 2, dtype=dtype, device=device)
    uvn, mask, grads = _run(_warp_path, queries, cams, cot)
    ref_uvn, ref_mask, ref_grads = _run(_torch_path, queries, cams, cot)
    assert uvn.dtype == dtype and mask.dtype == torch.bool and uvn.shape == ref_uvn.shape
    assert torch.equal(mask, ref_mask)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=2e-5, atol=1e-4)
    torch.testing.assert_close(uvn, ref_uvn, **tol)
    for name, g, r in zip(("means", "scales", "quats", "learned"), grads, ref_grads):
        # per query: a query with a point behind a camera has gradients ~ f / eps, the others O(1)
        scale = r.abs().flatten(1).amax(1).clamp_min(1.0).reshape(-1, *[1] * (r.dim() - 1))
        torch.testing.assert_close(g / scale, r / scale, **tol, msg=name)


def test_the_cases_cover_behind_outside_and_inside(device):
    queries = _queries(6, 2, torch.float64, device, seed=6)
    _, mask = _torch_path(*queries, *_cameras(torch.float64, device))
    from focusgs_warp.geometry import project_points

    local = torch.cat([fixed_offsets(FIX, dtype=torch.float64, device=device)[None].expand(6, 7, 3), queries[3]], 1)
    _, _, front = project_points(gaussian_key_points(*queries[:3], local), *_cameras(torch.float64, device), eps=EPS)
    assert (~front).any() and (front & ~mask).any() and mask.any()


def test_result_unpacks_like_project_to_unit():
    queries = _queries(3, 1, torch.float64, "cpu")
    out = _warp_path(*queries, *_cameras(torch.float64, "cpu"))
    assert isinstance(out, KeyPointProjection)
    uvn, mask = out
    assert uvn is out.uvn and mask is out.mask and not mask.requires_grad


def test_gradcheck_float64():
    """float64 gradcheck in means, scales, quats and learned offsets (no point near eps or the image borders)."""
    means, scales, quats, learned = _queries(4, 2, torch.float64, "cpu", seed=3)
    Ks, vm = _cameras(torch.float64, "cpu")
    uvn, _ = _torch_path(means, scales, quats, learned, Ks, vm)
    from focusgs_warp.geometry import project_points

    local = torch.cat([fixed_offsets(FIX, dtype=torch.float64)[None].expand(4, 7, 3), learned], 1)
    _, depth, _ = project_points(gaussian_key_points(means, scales, quats, local), Ks, vm, eps=EPS)
    assert (depth - EPS).abs().min() > 1e-3 and (depth <= EPS).any()  # behind points, none near eps
    args = [t.requires_grad_(True) for t in (means, scales, quats, learned)]
    assert torch.autograd.gradcheck(lambda *a: _warp_path(*a, Ks, vm).uvn, args, eps=1e-6, atol=1e-5, rtol=1e-6)


@pytest.mark.parametrize("torch_autocast", [False, True], ids=["torch-fp32", "torch-autocast"])
def test_autocast_bf16_stays_float32(torch_autocast):
    """Under bf16 autocast (learned offsets in bf16, as the model's Linear gives them) the op computes in float32:
    it equals the torch path, run without autocast and under it (whose geometry turns autocast off)."""
    means, scales, quats, learned = _queries(5, 2, torch.float32, "cpu", seed=1)
    Ks, vm = _cameras(torch.float32, "cpu")
    cot = torch.randn(3, 5, 9, 2)
    results = []
    for fn, autocast in ((_warp_path, True), (_torch_path, torch_autocast)):
        leaves = [t.detach().clone().requires_grad_(True) for t in (means, scales, quats, learned)]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            uvn, mask = fn(leaves[0], leaves[1], leaves[2], leaves[3].bfloat16(), Ks, vm)
        results.append((uvn, mask, torch.autograd.grad(uvn, leaves, cot)))
    (a, ma, ga), (b, mb, gb) = results
    assert a.dtype == b.dtype == torch.float32 and torch.equal(ma, mb)
    torch.testing.assert_close(a, b, rtol=2e-5, atol=1e-4)
    assert [g.dtype for g in ga] == [torch.float32] * 4
    for x, y in zip(ga, gb):
        s = max(float(y.abs().max()), 1.0)
        torch.testing.assert_close(x / s, y / s, rtol=2e-5, atol=2e-5)


def test_inputs_are_computed_in_the_means_dtype():
    """float64 means with float32 scales and cameras: computed in float64, each gradient in its input's dtype."""
    means, scales, quats, learned = _queries(4, 1, torch.float64, "cpu")
    Ks, vm = _cameras(torch.float32, "cpu")
    leaves = [means.clone().requires_grad_(True), scales.float().requires_grad_(True), quats.requires_grad_(True),
              learned.requires_grad_(True)]
    uvn, _ = _warp_path(*leaves, Ks, vm)
    assert uvn.dtype == torch.float64
    ref, _ = _torch_path(means, scales.float().double(), quats, learned, Ks.double(), vm.double())
    torch.testing.assert_close(uvn, ref, rtol=1e-12, atol=1e-12)
    grads = torch.autograd.grad(uvn.sum(), leaves)
    assert [g.dtype for g in grads] == [torch.float64, torch.float32, torch.float64, torch.float64]


def test_one_launch_forward_one_backward_no_sync(monkeypatch):
    from torch.utils._python_dispatch import TorchDispatchMode

    names, launches = [], []
    launch = wp.launch
    monkeypatch.setattr(wp, "launch", lambda kernel, *a, **k: (launches.append(kernel.key), launch(kernel, *a, **k)))

    class Ops(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            names.append(func.__name__.split(".")[0])
            return func(*args, **(kwargs or {}))

    queries = [t.requires_grad_(True) for t in _queries(5, 2, torch.float32, "cpu")]
    with Ops():
        uvn, _ = _warp_path(*queries, *_cameras(torch.float32, "cpu"))
        uvn.sum().backward()
    assert launches == ["key_points_fwd", "key_points_bwd"]
    assert not {"_local_scalar_dense", "nonzero", "item"} & set(names)


def test_empty_queries(device):
    means, scales, quats, learned = _queries(0, 2, torch.float32, device)
    leaves = [t.requires_grad_(True) for t in (means, scales, quats, learned)]
    uvn, mask = _warp_path(*leaves, *_cameras(torch.float32, device))
    assert uvn.shape == (3, 0, 9, 2) and mask.shape == (3, 0, 9)
    uvn.sum().backward()
    assert all(t.grad is not None and t.grad.shape == t.shape for t in leaves)


def test_no_learned_offsets_and_learned_none_agree():
    """learned_offsets=None and an empty [Q, 0, 3] tensor give the 7 fixed points."""
    means, scales, quats, _ = _queries(3, 0, torch.float64, "cpu")
    cams = _cameras(torch.float64, "cpu")
    a = _warp_path(means, scales, quats, None, *cams)
    b = _warp_path(means, scales, quats, means.new_zeros(3, 0, 3), *cams)
    assert a.uvn.shape == (3, 3, 7, 2) and torch.equal(a.uvn, b.uvn) and torch.equal(a.mask, b.mask)


def test_bad_inputs_name_the_argument():
    means, scales, quats, learned = _queries(3, 2, torch.float32, "cpu")
    Ks, vm = _cameras(torch.float32, "cpu")

    def call(**kw):
        args = dict(means=means, scales=scales, quats_wxyz=quats, learned_offsets=learned, Ks=Ks, viewmats=vm)
        opts = dict(fix_scale=FIX, image_size=IMAGE, eps=EPS)
        for k, v in kw.items():
            (opts if k in opts else args)[k] = v
        return project_key_points_warp(*args.values(), **opts)

    for kw, err, name in [
        (dict(means=means[:, :2]), ValueError, "means"),
        (dict(means=means.half()), TypeError, "means"),
        (dict(scales=scales[:2]), ValueError, "scales"),
        (dict(quats_wxyz=quats[:, :3]), ValueError, "quats_wxyz"),
        (dict(learned_offsets=learned[:, :, :2]), ValueError, "learned_offsets"),
        (dict(learned_offsets=learned.long()), TypeError, "learned_offsets"),
        (dict(Ks=Ks[:, :2]), ValueError, "Ks"),
        (dict(viewmats=vm[:2]), ValueError, "viewmats"),
        (dict(viewmats=vm[:, :3]), ValueError, "viewmats"),
        (dict(Ks=Ks.numpy()), TypeError, "Ks"),
        (dict(viewmats=vm.to("meta")), ValueError, "viewmats on meta"),
        (dict(Ks=Ks.clone().requires_grad_(True)), ValueError, "Ks: requires grad"),
        (dict(eps=0.0), ValueError, "eps"),
        (dict(fix_scale=float("nan")), ValueError, "fix_scale"),
        (dict(image_size=(30,)), ValueError, "image_size"),
        (dict(image_size=(30.0, 40)), ValueError, "image_size"),
    ]:
        with pytest.raises(err, match=name):
            call(**kw)
    with torch.no_grad():  # cameras that require grad are fine when no graph is built
        call(Ks=Ks.clone().requires_grad_(True))


def test_tiny_quaternions_are_divided_by_the_normalize_eps():
    """|q| < 1e-12: F.normalize divides by 1e-12 (not a unit quaternion); values and gradients follow it."""
    means, scales, quats, learned = _queries(3, 1, torch.float64, "cpu", seed=4)
    quats = torch.cat([quats[:1] * 3e-13 / quats[:1].norm(), torch.zeros(1, 4, dtype=torch.float64), quats[2:]])
    cams = _cameras(torch.float64, "cpu")
    cot = torch.randn(3, 3, 8, 2, dtype=torch.float64)
    uvn, mask, grads = _run(_warp_path, (means, scales, quats, learned), cams, cot)
    ref_uvn, ref_mask, ref_grads = _run(_torch_path, (means, scales, quats, learned), cams, cot)
    assert torch.equal(mask, ref_mask)
    torch.testing.assert_close(uvn, ref_uvn, rtol=1e-12, atol=1e-12)
    assert ref_grads[2][0].abs().max() > 1e9 and (ref_grads[2][1] == 0).all()  # ~ 1 / 1e-12; zero at q = 0
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-11, atol=1e-9)
