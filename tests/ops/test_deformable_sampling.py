"""sample_multiview_warp against its torch twin sample_multiview: values, gradients, dtypes, edges, bad input."""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from focusgs_warp.model.deformable_attention import masked_joint_softmax, sample_multiview
from focusgs_warp.ops.deformable_sampling import sample_multiview_warp

V, Q, P, G, C = 3, 9, 5, 2, 6
SIZES = ((5, 9), (3, 4))


def _inputs(dtype, device, *, levels=2, seed=0, zero_pairs=True, zeros=True, edges=True):
    """Maps, coordinates (some outside, some on borders and pixel centres), weights with zero pairs and zeros."""
    g = torch.Generator().manual_seed(seed)
    maps = [torch.randn(V, C, h, w, generator=g, dtype=torch.float64) for h, w in SIZES[:levels]]
    uvn = torch.rand(V, Q, P, 2, generator=g, dtype=torch.float64) * 1.6 - 0.3
    if edges:
        uvn[0, 0] = torch.tensor([[0.0, 0.5], [1.0, 0.5], [0.5, 0.0], [0.5, 1.0], [1.0, 1.0]], dtype=torch.float64)
        uvn[1, 0] = torch.tensor([[-0.5, 0.2], [1.5, 0.2], [0.3, -0.7], [5.0, 5.0], [0.5 / 9, 0.5 / 5]],
                                 dtype=torch.float64)  # grid -2, +2, clamped, far outside, a pixel centre
        uvn[2, 0, :3] = torch.tensor([[1 / 9, 2 / 5], [4 / 9, 1 / 5], [1 / 3, 2 / 3]], dtype=torch.float64)  # corners
    weights = torch.rand(Q, V, levels, P, G, generator=g, dtype=torch.float64) + 0.05
    if zero_pairs:
        weights = weights * (torch.rand(Q, V, 1, 1, 1, generator=g) < 0.5)  # about half the pairs unseen
        weights[0, :2] = 0.5  # the edge points above are read
    if zeros:
        weights[0, 0, 0, 1, 0] = weights[3, 2, :, 2, :] = 0.0  # single zeros inside seen pairs
    return [t.to(device=device, dtype=dtype) for t in maps], uvn.to(device, dtype), weights.to(device, dtype)


def _grads(fn, maps, uvn, weights, cot):
    args = [t.detach().clone().requires_grad_(True) for t in (*maps, uvn, weights)]
    out = fn(args[:-2], args[-2], args[-1])
    grads = torch.autograd.grad(out, args, cot)
    return out, grads


def _tol(dtype):
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-12, "rtol": 1e-11}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("levels", [1, 2])
def test_values_and_gradients_equal_the_torch_twin(device, dtype, levels):
    """Forward, map and coordinate gradients equal sample_multiview's; weight gradients where the weight is non-zero
    (0 for a zero weight: the twin forms it only when the zero's pair has another non-zero weight)."""
    maps, uvn, weights = _inputs(dtype, device, levels=levels)
    cot = torch.randn(Q, C, dtype=dtype, device=device)
    got, g_got = _grads(sample_multiview_warp, maps, uvn, weights, cot)
    ref, g_ref = _grads(sample_multiview, maps, uvn, weights, cot)
    assert got.dtype == ref.dtype == dtype and got.shape == (Q, C)
    torch.testing.assert_close(got, ref, **_tol(dtype))
    names = [f"map{i}" for i in range(levels)] + ["uvn"]
    for name, a, b in zip(names, g_got, g_ref):
        torch.testing.assert_close(a, b, **_tol(dtype), msg=name)
    seen = weights != 0
    torch.testing.assert_close(g_got[-1][seen], g_ref[-1][seen], **_tol(dtype))
    assert (g_got[-1][~seen] == 0).all()
    assert (g_ref[-1][~seen] != 0).any()  # the twin's pair-level reads (see the docstring): why they differ here
    assert (g_got[-2][1, 0, 2:4] == 0).all()  # clamped / far-outside points get no coordinate gradient


def test_logit_gradients_equal_through_the_masked_softmax(device):
    """Upstream of the softmax that makes the weights, the zero-weight difference vanishes: logits' gradients agree."""
    maps, uvn, weights = _inputs(torch.float64, device)
    logits = torch.randn(Q, V, 2, P, G, dtype=torch.float64, device=device, requires_grad=True)
    mask = (weights != 0).expand_as(logits)
    cot = torch.randn(Q, C, dtype=torch.float64, device=device)
    ga, gb = (torch.autograd.grad(f(maps, uvn, masked_joint_softmax(logits, mask)), logits, cot)[0]
              for f in (sample_multiview_warp, sample_multiview))
    torch.testing.assert_close(ga, gb, atol=1e-12, rtol=1e-11)


def test_gradcheck_float64():
    """float64 gradcheck in maps, coordinates and (non-zero) weights, two levels, points inside and outside."""
    maps, uvn, weights = _inputs(torch.float64, "cpu", zero_pairs=False, zeros=False, edges=False)
    args = [t.requires_grad_(True) for t in (uvn, weights, *maps)]
    assert torch.autograd.gradcheck(lambda u, w, *m: sample_multiview_warp(list(m), u, w), args, eps=1e-6, atol=1e-6)


def test_gradcheck_float64_with_zero_weights():
    """With exact zeros in the weights (whose own gradient is defined 0), gradcheck in maps and coordinates."""
    maps, uvn, weights = _inputs(torch.float64, "cpu", edges=False)
    args = [t.requires_grad_(True) for t in (uvn, *maps)]
    assert torch.autograd.gradcheck(lambda u, *m: sample_multiview_warp(list(m), u, weights), args, eps=1e-6,
                                    atol=1e-6)


def test_autocast_bf16_maps_match_the_twin():
    """bf16 maps and weights under autocast: read as float32, returned in bf16, gradients in each input's dtype."""
    maps, uvn, weights = _inputs(torch.float32, "cpu", levels=1)
    maps, weights = [m.bfloat16() for m in maps], weights.bfloat16()
    cot = torch.randn(Q, C).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got, g_got = _grads(sample_multiview_warp, maps, uvn, weights, cot)
        ref, g_ref = _grads(sample_multiview, maps, uvn, weights, cot)
    assert got.dtype == ref.dtype == torch.bfloat16
    assert [g.dtype for g in g_got] == [torch.bfloat16, torch.float32, torch.bfloat16]
    torch.testing.assert_close(got, ref, atol=1e-2, rtol=1e-2)
    for a, b in zip(g_got[:-1], g_ref[:-1]):
        torch.testing.assert_close(a.float(), b.float(), atol=2e-2, rtol=2e-2)


def test_mixed_float_dtypes_compute_in_float64():
    """float32 maps with float64 weights: computed in float64, returned in result_type (float64)."""
    maps, uvn, weights = _inputs(torch.float64, "cpu", levels=1)
    out = sample_multiview_warp([maps[0].float()], uvn, weights)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, sample_multiview([maps[0].float().double()], uvn, weights), atol=1e-12, rtol=0)


def test_nothing_seen_gives_zeros_and_zero_gradients(device):
    maps, uvn, weights = _inputs(torch.float32, device)
    weights = torch.zeros_like(weights)
    out, grads = _grads(sample_multiview_warp, maps, uvn, weights, torch.ones(Q, C, device=device))
    assert not out.any() and all(g is not None and not g.any() for g in grads)


def test_empty_queries(device):
    maps, _, _ = _inputs(torch.float32, device)
    uvn = torch.zeros(V, 0, P, 2, device=device, requires_grad=True)
    weights = torch.zeros(0, V, 2, P, G, device=device, requires_grad=True)
    out = sample_multiview_warp(maps, uvn, weights)
    assert out.shape == (0, C)
    out.sum().backward()
    assert uvn.grad.shape == uvn.shape and weights.grad.shape == weights.shape


SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "bincount", "unique_dim", "_unique2"}


class _Ops(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.names = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.append(func.__name__.split(".")[0])
        return func(*args, **(kwargs or {}))


def test_no_host_sync_forward_or_backward():
    """The fused op issues no operator that reads a device value back (the twin issues nonzero and bincount)."""
    maps, uvn, weights = _inputs(torch.float32, "cpu")
    for fn, expect_sync in ((sample_multiview_warp, False), (sample_multiview, True)):
        args = [t.detach().clone().requires_grad_(True) for t in (*maps, uvn, weights)]
        with _Ops() as ops:
            fn(args[:2], args[2], args[3]).sum().backward()
        assert bool(SYNC_OPS & set(ops.names)) == expect_sync, (fn.__name__, ops.names)


def test_bad_inputs_name_the_argument():
    maps, uvn, weights = _inputs(torch.float32, "cpu")
    with pytest.raises(ValueError, match="feature_maps"):
        sample_multiview_warp([], uvn, weights)
    with pytest.raises(ValueError, match="feature_maps"):
        sample_multiview_warp(maps[0], uvn, weights)
    with pytest.raises(ValueError, match=r"feature_maps\[1\]"):
        sample_multiview_warp([maps[0], maps[1][:2]], uvn, weights)
    with pytest.raises(ValueError, match="uvn"):
        sample_multiview_warp(maps, uvn[..., :1], weights)
    with pytest.raises(ValueError, match="uvn"):
        sample_multiview_warp(maps, uvn[:2], weights)
    with pytest.raises(ValueError, match="weights"):
        sample_multiview_warp(maps, uvn, weights[:, :, :1])  # 1 level given for 2 maps
    with pytest.raises(ValueError, match="weights"):
        sample_multiview_warp(maps, uvn, weights[..., :1].expand(-1, -1, -1, -1, 4))  # G = 4 does not divide C = 6
    with pytest.raises(TypeError, match="uvn"):
        sample_multiview_warp(maps, uvn.long(), weights)
    with pytest.raises(TypeError, match=r"feature_maps\[0\]"):
        sample_multiview_warp([maps[0].numpy(), maps[1]], uvn, weights)
    with pytest.raises(ValueError, match="weights on meta"):
        sample_multiview_warp(maps, uvn, weights.to("meta"))
    with pytest.raises(ValueError, match="at most 8 levels"):
        sample_multiview_warp([maps[0]] * 9, uvn, weights[:, :, :1].expand(-1, -1, 9, -1, -1))
