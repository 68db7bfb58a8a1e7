"""Tests of the Warp submanifold sparse conv (focusgs_warp.ops.sparse_conv) against dense/pairwise twins."""

from __future__ import annotations

import math

import pytest
import torch

from focusgs_warp.ops.sparse_conv import (
    SparseConv3d,
    VoxelGeometry,
    build_voxel_geometry,
    conv3d_weight_to_sparse,
    sparse_conv3d,
    sparse_conv3d_voxels,
    voxel_pool,
    voxel_unpool,
)
from focusgs_warp.reference.sparse_conv import (
    sparse_conv3d_dense,
    sparse_conv3d_pairwise,
    sparse_weight_to_conv3d,
    voxelize_reference,
)


@pytest.fixture(autouse=True)
def _no_tf32():
    """The dense twin must be exact fp32 on CUDA too: keep cuDNN/cuBLAS off TF32 during these tests."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def _problem(device, *, q=300, c_in=5, c_out=6, k=3, dtype=torch.float32, spread=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = (torch.rand(q, 3, generator=g, dtype=torch.float64) * 2 - 1) * spread
    feats = torch.randn(q, c_in, generator=g, dtype=torch.float64)
    w = torch.randn(k ** 3, c_in, c_out, generator=g, dtype=torch.float64) / math.sqrt(c_in * k ** 3)
    b = torch.randn(c_out, generator=g, dtype=torch.float64)
    return [t.to(device=device, dtype=dtype) for t in (pos, feats, w, b)]


def _tol(dtype):
    return {"atol": 1e-5, "rtol": 1e-4} if dtype == torch.float32 else {"atol": 1e-11, "rtol": 1e-10}


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_backward_match_dense_conv3d(device, k, dtype):
    """Outputs and gradients (features, weight, bias) match a dense conv3d on the occupied box."""
    pos, feats, w, b = _problem(device, k=k, dtype=dtype)
    vs, origin = 0.27, (0.05, -0.1, 0.0)
    args = [t.clone().requires_grad_(i > 0) for i, t in enumerate((pos, feats, w, b))]
    refs = [t.clone().requires_grad_(i > 0) for i, t in enumerate((pos, feats, w, b))]
    geom = build_voxel_geometry(pos, voxel_size=vs, origin=origin, kernel_sizes=(k,))
    out = sparse_conv3d(geom, args[1], args[2], args[3])
    ref = sparse_conv3d_dense(refs[0], refs[1], refs[2], refs[3], voxel_size=vs, origin=origin)
    torch.testing.assert_close(out, ref, **_tol(dtype))
    cot = torch.randn_like(out)
    grads = torch.autograd.grad(out, args[1:], cot)
    ref_grads = torch.autograd.grad(ref, refs[1:], cot)
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want, **_tol(dtype))


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tiled_path_matches_dense_conv3d(device, k, dtype):
    """The tiled implicit-GEMM path (C = 16) matches the dense twin in outputs and all gradients."""
    pos, feats, w, b = _problem(device, q=400, c_in=16, c_out=16, k=k, dtype=dtype)
    args = [t.clone().requires_grad_() for t in (feats, w, b)]
    refs = [t.clone().requires_grad_() for t in (feats, w, b)]
    geom = build_voxel_geometry(pos, voxel_size=0.25, kernel_sizes=(k,))
    out = sparse_conv3d(geom, *args, algo="tile")
    ref = sparse_conv3d_dense(pos, *refs, voxel_size=0.25)
    torch.testing.assert_close(out, ref, **_tol(dtype))
    cot = torch.randn_like(out)
    for got, want in zip(torch.autograd.grad(out, args, cot), torch.autograd.grad(ref, refs, cot)):
        torch.testing.assert_close(got, want, **_tol(dtype))
    simt = sparse_conv3d(geom, feats, w, b, algo="simt")
    torch.testing.assert_close(out.detach(), simt, **_tol(dtype))


@pytest.mark.parametrize("k", [3, 5])
def test_gradcheck_float64(device, k):
    """float64 gradcheck of features, weight and bias on a tiny input."""
    pos, feats, w, b = _problem(device, q=10, c_in=2, c_out=2, k=k, dtype=torch.float64, spread=0.4)
    geom = build_voxel_geometry(pos, voxel_size=0.25, kernel_sizes=(k,))
    assert geom.num_voxels < geom.num_points  # duplicates exercise the mean-pool path
    inputs = (feats.requires_grad_(), w.requires_grad_(), b.requires_grad_())
    assert torch.autograd.gradcheck(lambda f, ww, bb: sparse_conv3d(geom, f, ww, bb), inputs, eps=1e-6, atol=1e-8)


def test_geometry_matches_reference_voxelization(device):
    """Coords, point -> voxel map and counts equal torch.unique of floor((p - origin) / voxel_size)."""
    pos, *_ = _problem(device, q=800, spread=3.0)
    geom = build_voxel_geometry(pos, voxel_size=0.5, origin=(0.1, 0.2, -0.3), kernel_sizes=(3, 5))
    coords, p2v, counts = voxelize_reference(pos, voxel_size=0.5, origin=(0.1, 0.2, -0.3))
    assert torch.equal(geom.coords.long(), coords)
    assert torch.equal(geom.point_to_voxel.long(), p2v)
    assert torch.equal(geom.counts.long(), counts)
    assert geom.nbr(3).shape == (geom.num_voxels, 27) and geom.nbr(5).shape == (geom.num_voxels, 125)
    assert geom.table_keys.shape[0] >= 2 * geom.num_voxels  # load factor <= 0.5


def test_single_voxel(device):
    """One voxel: only the centre tap acts, out = W[centre]^T x + b."""
    pos = torch.tensor([[0.5, 0.5, 0.5]], device=device)
    feats = torch.randn(1, 3, device=device)
    w = torch.randn(27, 3, 4, device=device)
    b = torch.randn(4, device=device)
    geom = build_voxel_geometry(pos, voxel_size=1.0)
    out = sparse_conv3d(geom, feats, w, b)
    torch.testing.assert_close(out, feats @ w[13] + b)


def test_all_queries_in_one_voxel_share_the_mean(device):
    """Many queries in one voxel all receive W[centre]^T mean(features) + b."""
    pos = torch.rand(50, 3, device=device) * 0.9
    feats = torch.randn(50, 3, device=device, requires_grad=True)
    w = torch.randn(125, 3, 2, device=device)
    b = torch.randn(2, device=device)
    geom = build_voxel_geometry(pos, voxel_size=1.0, kernel_sizes=(5,))
    assert geom.num_voxels == 1 and geom.counts.tolist() == [50]
    out = sparse_conv3d(geom, feats, w, b)
    want = (feats.mean(0) @ w[62] + b).expand(50, 2)
    torch.testing.assert_close(out, want)
    (adj,) = torch.autograd.grad(out.sum(), feats)
    torch.testing.assert_close(adj, w[62].sum(1).expand(50, 3))  # 50 outputs x 1/50 each


def test_pool_unpool_duplicate_rule(device):
    """voxel_pool is the per-voxel mean; voxel_unpool hands each query its voxel's row."""
    pos, feats, *_ = _problem(device, q=400, spread=0.6)
    geom = build_voxel_geometry(pos, voxel_size=0.3)
    pooled = voxel_pool(geom, feats)
    p2v = geom.point_to_voxel.long()
    want = torch.zeros_like(pooled).index_add(0, p2v, feats) / geom.counts[:, None].to(feats.dtype)
    torch.testing.assert_close(pooled, want)
    torch.testing.assert_close(voxel_unpool(geom, pooled), pooled[p2v])


@pytest.mark.parametrize("k", [3, 5])
def test_negative_and_far_apart_coordinates(device, k):
    """Clusters far apart (and at negative coordinates) match the pairwise twin, fwd and bwd."""
    g = torch.Generator().manual_seed(7)
    centres = torch.tensor([[-9.0e4, 3.0, -2.0], [0.0, 0.0, 0.0], [7.5e4, -6.0e4, 1.0e4]], dtype=torch.float64)
    pos = (centres.repeat_interleave(40, 0) + torch.rand(120, 3, generator=g, dtype=torch.float64) * 1.5).to(device)
    _, feats, w, b = _problem(device, q=120, c_in=3, c_out=4, k=k, dtype=torch.float64)
    feats.requires_grad_()
    w.requires_grad_()
    geom = build_voxel_geometry(pos, voxel_size=0.4, kernel_sizes=(k,))
    assert int(geom.coords.min()) < -1e5 and int(geom.coords.max()) > 1e5
    out = sparse_conv3d(geom, feats, w, b)
    ref = sparse_conv3d_pairwise(pos, feats, w, b, voxel_size=0.4)
    torch.testing.assert_close(out, ref, **_tol(torch.float64))
    cot = torch.randn_like(out)
    for got, want in zip(torch.autograd.grad(out, (feats, w), cot), torch.autograd.grad(ref, (feats, w), cot)):
        torch.testing.assert_close(got, want, **_tol(torch.float64))


def test_empty_input(device):
    """Q = 0 gives [0, C_out] outputs and zero weight/bias gradients."""
    pos = torch.zeros(0, 3, device=device)
    geom = build_voxel_geometry(pos, voxel_size=0.5, kernel_sizes=(3, 5))
    assert geom.num_voxels == 0 and geom.nbr(5).shape == (0, 125)
    layer = SparseConv3d(4, 3, 3, voxel_size=0.5).to(device)
    feats = torch.zeros(0, 4, device=device, requires_grad=True)
    out = layer(geom, feats)
    assert out.shape == (0, 3)
    out.sum().backward()
    assert torch.equal(layer.weight.grad, torch.zeros_like(layer.weight))
    assert torch.equal(layer.bias.grad, torch.zeros_like(layer.bias))
    assert feats.grad.shape == (0, 4)
    w16 = torch.randn(27, 16, 16, device=device, requires_grad=True)
    out16 = sparse_conv3d(geom, torch.zeros(0, 16, device=device), w16, algo="tile")
    assert out16.shape == (0, 16)
    (adj_w,) = torch.autograd.grad(out16.sum(), w16)
    assert torch.equal(adj_w, torch.zeros_like(w16))


def test_table_at_load_limit(device):
    """M = 1024 voxels fill exactly half of a 2048-slot table; the conv still matches the dense twin."""
    idx = torch.stack(torch.meshgrid(*[torch.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = ((idx * 2).double() + 0.5).to(device)  # every other voxel: a 512-voxel lattice
    pos = torch.cat([pos, pos + torch.tensor([0.0, 1.0, 0.0], device=device)])  # neighbours along y
    _, feats, w, b = _problem(device, q=pos.shape[0], c_in=3, c_out=2, dtype=torch.float64)
    geom = build_voxel_geometry(pos, voxel_size=1.0)
    assert geom.num_voxels == 1024 and geom.table_keys.shape[0] == 2048
    ref = sparse_conv3d_dense(pos, feats, w, b, voxel_size=1.0)
    torch.testing.assert_close(sparse_conv3d(geom, feats, w, b), ref, **_tol(torch.float64))


@pytest.mark.parametrize("algo", ["simt", "tile"])
def test_repeated_runs_identical(device, algo):
    """Geometry, outputs and gradients are bitwise identical across runs."""
    pos, feats, w, b = _problem(device, q=2000, c_in=16, c_out=16, spread=2.0)
    results = []
    for _ in range(2):
        geom = build_voxel_geometry(pos, voxel_size=0.2)
        ww = w.clone().requires_grad_()
        f = feats.clone().requires_grad_()
        out = sparse_conv3d(geom, f, ww, b, algo=algo)
        out.backward(torch.ones_like(out))
        results.append([geom.coords, geom.point_to_voxel, geom.nbr(3), out, f.grad, ww.grad])
    for a, c in zip(*results):
        assert torch.equal(a, c)


def test_module_init_matches_torch_conv3d(device):
    """Same seed: SparseConv3d's weight/bias equal nn.Conv3d's (permuted to [K^3, C_in, C_out])."""
    torch.manual_seed(3)
    dense = torch.nn.Conv3d(4, 6, 3, padding=1)
    torch.manual_seed(3)
    layer = SparseConv3d(4, 6, 3, voxel_size=0.5)
    torch.testing.assert_close(layer.weight, conv3d_weight_to_sparse(dense.weight), rtol=0, atol=0)
    torch.testing.assert_close(sparse_weight_to_conv3d(layer.weight), dense.weight, rtol=0, atol=0)
    torch.testing.assert_close(layer.bias, dense.bias, rtol=0, atol=0)
    assert tuple(SparseConv3d(4, 6, 5, voxel_size=0.5, bias=False).weight.shape) == (125, 4, 6)


def test_module_positions_and_geometry_agree(device):
    """Module forward from positions equals forward from a prebuilt geometry and the dense twin."""
    pos, feats, *_ = _problem(device, q=200)
    layer = SparseConv3d(5, 7, 5, voxel_size=0.3).to(device)
    geom = build_voxel_geometry(pos, voxel_size=0.3, kernel_sizes=(5,))
    out = layer(pos, feats)
    assert torch.equal(out, layer(geom, feats))
    ref = sparse_conv3d_dense(pos, feats, layer.weight, layer.bias, voxel_size=0.3)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="voxel_size"):
        layer(build_voxel_geometry(pos, voxel_size=0.2), feats)


def test_bad_inputs_raise_clear_errors(device):
    """Wrong shapes, dtypes, values and ranges raise errors naming the argument."""
    pos = torch.rand(10, 3, device=device)
    with pytest.raises(ValueError, match="positions"):
        build_voxel_geometry(pos[:, :2], voxel_size=0.1)
    with pytest.raises(TypeError, match="positions"):
        build_voxel_geometry(pos.long(), voxel_size=0.1)
    for bad in (float("nan"), float("inf"), -float("inf")):  # told apart from the range error
        nonfinite = pos.clone()
        nonfinite[3, 1] = bad
        with pytest.raises(ValueError, match="positions: contains NaN or inf values"):
            build_voxel_geometry(nonfinite, voxel_size=0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        build_voxel_geometry(pos, voxel_size=0.0)
    with pytest.raises(ValueError, match="origin"):
        build_voxel_geometry(pos, voxel_size=0.1, origin=(0.0, 1.0))
    with pytest.raises(ValueError, match="kernel_size"):
        build_voxel_geometry(pos, voxel_size=0.1, kernel_sizes=(4,))
    with pytest.raises(TypeError, match="kernel_sizes"):
        build_voxel_geometry(pos, voxel_size=0.1, kernel_sizes=3)
    with pytest.raises(ValueError, match="outside the voxel coordinate range"):
        build_voxel_geometry(torch.tensor([[0.0, 0.0, 0.0], [3.0e5, 0.0, 0.0]], device=device), voxel_size=0.1)
    geom = build_voxel_geometry(pos, voxel_size=0.1)
    feats, w = torch.randn(10, 4, device=device), torch.randn(27, 4, 2, device=device)
    with pytest.raises(ValueError, match="features"):
        sparse_conv3d(geom, feats[:9], w)
    with pytest.raises(TypeError, match="weight"):
        sparse_conv3d(geom, feats, w.double())
    with pytest.raises(ValueError, match="weight"):
        sparse_conv3d(geom, feats, torch.randn(27, 5, 2, device=device))
    with pytest.raises(ValueError, match="weight"):
        sparse_conv3d(geom, feats, torch.randn(8, 4, 2, device=device))
    with pytest.raises(ValueError, match="bias"):
        sparse_conv3d(geom, feats, w, torch.randn(3, device=device))
    with pytest.raises(TypeError, match="geometry"):
        sparse_conv3d(pos, feats, w)
    with pytest.raises(ValueError, match="voxel_features"):
        sparse_conv3d_voxels(geom, feats[:1] if geom.num_voxels != 1 else feats, w)
    with pytest.raises(ValueError, match="kernel_size"):
        SparseConv3d(4, 2, 2, voxel_size=0.1)
    with pytest.raises(ValueError, match="algo"):
        sparse_conv3d(geom, feats, w, algo="fast")
    with pytest.raises(ValueError, match="algo"):
        sparse_conv3d(geom, torch.randn(10, 5, device=device), torch.randn(27, 5, 2, device=device), algo="tile")
    assert isinstance(geom, VoxelGeometry)


def test_layer_under_autocast_computes_in_its_weight_dtype():
    """Under (CPU bf16) autocast a reduced-precision input runs in float32 and matches the float32 call on the
    same rounded input; outside autocast the same input is a dtype error naming the argument."""
    torch.manual_seed(0)
    layer = SparseConv3d(4, 3, 3, voxel_size=0.5)
    pos = torch.rand(40, 3) * 3
    geom = build_voxel_geometry(pos, voxel_size=0.5, kernel_sizes=(3,))
    feats = torch.randn(geom.num_points, 4).to(torch.bfloat16).requires_grad_()
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        out = layer(geom, feats)
    want = layer(geom, feats.detach().float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, want)
    out.sum().backward()
    assert feats.grad is not None and feats.grad.dtype == torch.bfloat16
    with pytest.raises(TypeError, match="features"):
        layer(geom, feats)


def test_layer_names_features_for_a_channel_mismatch_and_rejects_zero_channels(device):
    """A layer built for C_in=4 fed 5 channels blames ``features`` (not its weight); 0 channels fail at build."""
    layer = SparseConv3d(4, 2, 3, voxel_size=0.5, device=device)
    pos = torch.rand(20, 3, device=device) * 3
    with pytest.raises(ValueError, match=r"^features: expected shape \[Q, 4\] \(this layer's in_channels\), got \[20, 5\]"):
        layer(pos, torch.randn(20, 5, device=device))
    geom = build_voxel_geometry(pos, voxel_size=0.5)
    with pytest.raises(ValueError, match=r"^features: expected shape \[20, C_in\] with C_in=4"):
        sparse_conv3d(geom, torch.randn(20, 5, device=device), layer.weight.detach())
    for c_in, c_out in ((0, 2), (4, 0)):
        with pytest.raises(ValueError, match="in_channels" if c_in == 0 else "out_channels"):
            SparseConv3d(c_in, c_out, 3, voxel_size=0.5)
    with pytest.raises(ValueError, match=r"weight: expected C_in, C_out >= 1"):
        sparse_conv3d(geom, torch.randn(20, 0, device=device), torch.randn(27, 0, 2, device=device))
