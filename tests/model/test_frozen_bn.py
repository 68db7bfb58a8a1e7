"""focusgs_warp.model.backbone.FrozenBatchNorm2d against torchvision's (the reference): values, dtype, cache."""

import torch
import torchvision
from torch.utils._python_dispatch import TorchDispatchMode
from torchvision.ops import FrozenBatchNorm2d as Reference

from focusgs_warp.model.backbone import FrozenBatchNorm2d, build_resnet_trunk


def _pair(c=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = dict(weight=torch.randn(c, generator=g), bias=torch.randn(c, generator=g),
                 running_mean=torch.randn(c, generator=g), running_var=torch.rand(c, generator=g) + 0.1)
    ours, ref = FrozenBatchNorm2d(c), Reference(c)
    ours.load_state_dict(state)
    ref.load_state_dict(state)
    return ours, ref


class _Ops(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.names = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func.is_view:
            self.names.append(func._overloadpacket.__name__)
        return func(*args, **(kwargs or {}))


def test_matches_torchvision_in_float32():
    ours, ref = _pair()
    x = torch.randn(2, 16, 5, 7)
    torch.testing.assert_close(ours(x), ref(x), rtol=1e-6, atol=1e-6)


def test_keeps_a_bf16_input_in_bf16_where_torchvision_promotes_it():
    ours, ref = _pair()
    x = torch.randn(2, 16, 5, 7).bfloat16()
    assert ref(x).dtype == torch.float32  # the defect: fp32 buffers promote the bf16 activation
    out = ours(x)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref(x.float()), rtol=2e-2, atol=2e-2)


def test_a_cached_call_is_one_operator():
    ours, _ = _pair()
    x = torch.randn(1, 16, 4, 4)
    ours(x)  # fills the cache
    with _Ops() as ops:
        ours(x)
    assert ops.names == ["addcmul"]


def test_a_changed_buffer_is_seen():
    ours, ref = _pair()
    x = torch.randn(2, 16, 3, 3)
    ours(x)
    new_ours, new_ref = _pair(seed=1)
    ours.load_state_dict(new_ref.state_dict())  # in place: version counters move
    torch.testing.assert_close(ours(x), new_ref(x), rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        ours.running_var.mul_(4.0)
        new_ref.running_var.mul_(4.0)
    torch.testing.assert_close(ours(x), new_ref(x), rtol=1e-6, atol=1e-6)
    ours.double()  # replaced buffers
    new_ref.double()
    torch.testing.assert_close(ours(x.double()), new_ref(x.double()), rtol=1e-12, atol=1e-12)


def test_a_cache_filled_in_inference_mode_does_not_break_autograd():
    ours, ref = _pair()
    with torch.inference_mode():
        ours(torch.randn(1, 16, 2, 2))
    x = torch.randn(1, 16, 2, 2, requires_grad=True)
    ours(x).sum().backward()
    xr = x.detach().clone().requires_grad_(True)
    ref(xr).sum().backward()
    torch.testing.assert_close(x.grad, xr.grad, rtol=1e-6, atol=1e-6)


def test_a_frozen_resnet50_under_bf16_autocast_matches_torchvision_and_keeps_bf16():
    trunk = build_resnet_trunk("resnet50", frozen_bn=True).eval()
    ref = torchvision.models.resnet50(weights=None, norm_layer=Reference)
    del ref.fc, ref.avgpool
    state = trunk.state_dict()
    g = torch.Generator().manual_seed(0)
    for k, v in state.items():  # non-trivial statistics, so the BN does something
        if k.endswith("running_var"):
            v.copy_(torch.rand(v.shape, generator=g) + 0.5)
        elif k.endswith("running_mean") or k.endswith("bn1.bias") or k.endswith("bn2.bias"):
            v.copy_(0.1 * torch.randn(v.shape, generator=g))
    trunk.load_state_dict(state)
    ref.load_state_dict(state)
    x = torch.rand(1, 3, 64, 96)

    def run(m, x):
        return m.layer2(m.layer1(m.maxpool(m.relu(m.bn1(m.conv1(x))))))

    with torch.no_grad():
        torch.testing.assert_close(run(trunk, x), run(ref, x), rtol=1e-4, atol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            ours, theirs = run(trunk, x), run(ref, x)
    assert ours.dtype == torch.bfloat16 and theirs.dtype == torch.float32
    rel = (ours.float() - theirs).norm() / theirs.norm()
    assert rel < 0.05, rel
