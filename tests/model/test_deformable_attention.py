"""Tests for focusgs_warp.model.deformable_attention against the slow loop reference."""

import pytest
import torch
from torch import nn

from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.model.deformable_attention import (
    KeyPointBackend,
    MultiViewAggregation,
    MultiViewDeformableAttention,
    MultiViewDeformableAttentionConfig,
    Sampler,
    masked_joint_softmax,
    project_to_unit,
    sample_multiview,
)
from focusgs_warp.reference.deformable_attention import deformable_attention_reference

IMAGE = (30, 40)  # H, W pixels


def _cameras(dtype, device, V=3):
    eyes = [(4.0, 0.0, 0.5), (0.0, 4.0, 0.0), (-3.0, -3.0, 1.0)][:V]
    vm = torch.stack([look_at_viewmat(e, (0.0, 0.0, 0.0), dtype=torch.float64) for e in eyes])
    Ks = torch.tensor([[30.0, 0, 20.0], [0, 28.0, 15.0], [0, 0, 1]], dtype=torch.float64).repeat(V, 1, 1)
    return Ks.to(device, dtype), vm.to(device, dtype)


def _queries(Q, C, dtype, device, far=0):
    means = torch.rand(Q, 3, dtype=torch.float64) * 2 - 1
    if far:
        means[-far:] = torch.tensor([0.0, 0.0, 60.0], dtype=torch.float64)  # above every frustum
    scales = torch.rand(Q, 3, dtype=torch.float64) * 0.3 + 0.1
    scales[0] = 4.0  # a large query whose key points leave some images (partial masking)
    quats = torch.randn(Q, 4, dtype=torch.float64)
    feats = torch.randn(Q, C, dtype=torch.float64)
    return [t.to(device, dtype) for t in (feats, means, scales, quats)]


def _module(cfg, dtype, device):
    m = MultiViewDeformableAttention(cfg).to(device, dtype)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.4)
    return m.eval()


def _params(m):
    """Reference parameter dict (CPU leaf copies) and the (module parameter name, copy) pairs."""
    named = dict(m.named_parameters())
    copy = {n: p.detach().cpu().requires_grad_(True) for n, p in named.items()}
    a = "aggregation."
    params = {"weights_w": copy[a + "weights_fc.weight"], "weights_b": copy[a + "weights_fc.bias"],
              "out_w": copy[a + "output_proj.weight"], "out_b": copy[a + "output_proj.bias"], "camera": None}
    if m.aggregation.camera_encoder is not None:
        c = a + "camera_encoder."
        params["camera"] = [(copy[f"{c}{j}.weight"], copy[f"{c}{j}.bias"], copy[f"{c}{j + 2}.weight"],
                             copy[f"{c}{j + 2}.bias"]) for j in (0, 3)]  # (Linear, LayerNorm) x 2
    if m.learnable_fc is not None:
        params["learnable_w"], params["learnable_b"] = copy["learnable_fc.weight"], copy["learnable_fc.bias"]
    return params, list(copy.items())


def _ref_cfg(cfg):
    return {
        "fix_scale": cfg.fix_scale, "num_learnable": cfg.num_learnable, "learnable_scale": cfg.learnable_scale,
        "num_groups": cfg.num_groups, "depth_eps": cfg.depth_eps, "residual": cfg.residual.value,
        "use_camera_embed": cfg.use_camera_embed,
    }


@pytest.mark.parametrize("residual,camera", [("add", True), ("cat", False)])
def test_matches_reference_forward_and_backward(device, residual, camera):
    """Forward and input/parameter gradients equal the loop reference (float64, 2 levels, 1 far query)."""
    cfg = MultiViewDeformableAttentionConfig(
        embed_dims=8, num_groups=2, num_levels=2, num_learnable=2, learnable_scale=3.0,
        use_camera_embed=camera, num_cams=3, residual=residual,
    )
    m = _module(cfg, torch.float64, device)
    Ks, vm = _cameras(torch.float64, device)
    feats, means, scales, quats = _queries(4, 8, torch.float64, device, far=1)
    maps = [torch.randn(3, 8, h, w, dtype=torch.float64, device=device) for h, w in ((6, 8), (3, 4))]
    pos = torch.randn(4, 8, dtype=torch.float64, device=device)
    inputs = [feats, means, scales, quats, *maps, pos]
    for t in inputs:
        t.requires_grad_(True)
    out = m(feats, means, scales, quats, maps, Ks, vm, image_size=IMAGE, pos_embed=pos)
    cpu_in = [t.detach().cpu().requires_grad_(True) for t in inputs]
    params, pairs = _params(m)
    ref = deformable_attention_reference(
        *cpu_in[:4], cpu_in[4:6], Ks.cpu(), vm.cpu(), image_size=IMAGE, params=params, cfg=_ref_cfg(cfg),
        pos_embed=cpu_in[6],
    )
    assert out.shape == (4, cfg.out_dims)
    _, mask = project_to_unit(m.key_points(feats, means, scales, quats), Ks, vm, image_size=IMAGE, eps=1e-5)
    assert 0 < int(mask[:, 0].sum()) < mask[:, 0].numel() and not mask[:, 3].any()  # partial and all-miss rows
    torch.testing.assert_close(out.cpu(), ref, atol=1e-10, rtol=1e-9)
    cot = torch.randn_like(ref)
    names, copies = zip(*pairs)
    got = torch.autograd.grad(out, inputs + [dict(m.named_parameters())[n] for n in names], cot.to(device))
    want = torch.autograd.grad(ref, cpu_in + list(copies), cot)
    labels = ["features", "means", "scales", "quats", "map0", "map1", "pos"] + list(names)
    for label, g, w in zip(labels, got, want):
        torch.testing.assert_close(g.cpu(), w, atol=1e-9, rtol=1e-8, msg=label)

def test_mask_behind_and_outside(device):
    """Points behind a camera or outside its image are masked; points inside are not."""
    Ks, vm = _cameras(torch.float32, device, V=1)  # camera at (4, 0, 0.5) looking at the origin
    pts = torch.tensor([[[0.0, 0.0, 0.0], [8.0, 0.0, 0.5], [0.0, 0.0, 6.0], [0.0, 10.0, 0.0]]], device=device)
    uvn, mask = project_to_unit(pts, Ks, vm, image_size=IMAGE, eps=1e-5)
    assert mask.tolist() == [[[True, False, False, False]]]
    assert torch.isfinite(uvn).all()


def test_masked_softmax_zero_weight_and_all_missed_rows(device):
    """Masked entries weigh 0, valid ones sum to 1 per group, all-missed rows are 0 with finite grads."""
    logits = torch.randn(3, 2, 2, 4, 2, device=device, requires_grad=True)
    mask = torch.rand(3, 2, 2, 4, 2, device=device) > 0.5
    mask[0] = True
    mask[1, :, :, :, 0] = False  # group 0 of query 1 misses everything
    mask[2] = False
    w = masked_joint_softmax(logits, mask)
    assert (w[~mask] == 0).all()
    sums = w.sum(dim=(1, 2, 3))
    torch.testing.assert_close(sums[0], torch.ones(2, device=device))
    assert sums[1, 0] == 0 and sums[2].abs().max() == 0
    (w * torch.randn_like(w)).sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[~mask] == 0).all()


def test_all_missed_queries_give_residual_only_and_finite_grads(device):
    """Queries seen by no camera output proj(0) + feature, and every gradient stays finite."""
    cfg = MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2, num_learnable=2)
    m = _module(cfg, torch.float32, device)
    Ks, vm = _cameras(torch.float32, device)
    feats, means, scales, quats = _queries(3, 8, torch.float32, device, far=3)
    means.requires_grad_(True)
    fmap = torch.randn(3, 8, 6, 8, device=device, requires_grad=True)
    out = m(feats, means, scales, quats, [fmap], Ks, vm, image_size=IMAGE)
    torch.testing.assert_close(out, feats + m.aggregation.output_proj.bias)
    out.square().sum().backward()
    for t in [means.grad, fmap.grad] + [p.grad for p in m.parameters() if p.grad is not None]:
        assert torch.isfinite(t).all()


def test_pixel_centre_convention(device):
    """A point projecting to pixel centre (i + 0.5, j + 0.5) reads exactly that pixel at stride 1."""
    H, W = IMAGE
    fmap = torch.arange(H * W, dtype=torch.float64, device=device).reshape(1, 1, H, W)
    i, j = torch.tensor([0, 7, 39], device=device), torch.tensor([0, 12, 29], device=device)
    uvn = torch.stack([(i.double() + 0.5) / W, (j.double() + 0.5) / H], -1).reshape(1, 3, 1, 2)
    weights = torch.ones(3, 1, 1, 1, 1, dtype=torch.float64, device=device)
    out = sample_multiview([fmap], uvn, weights)
    torch.testing.assert_close(out[:, 0], (j * W + i).double(), atol=1e-9, rtol=0)


def test_gradcheck_float64_tiny():
    """float64 gradcheck through key points, projection, softmax and bilinear sampling."""
    cfg = MultiViewDeformableAttentionConfig(embed_dims=4, num_groups=2, num_learnable=1)
    m = _module(cfg, torch.float64, "cpu")
    Ks, vm = _cameras(torch.float64, "cpu", V=2)
    feats, means, scales, quats = _queries(2, 4, torch.float64, "cpu")
    fmap = torch.randn(2, 4, 3, 4, dtype=torch.float64)
    args = [t.requires_grad_(True) for t in (feats, means, scales, quats, fmap)]

    def fn(f, mu, s, q, fm):
        return m(f, mu, s, q, [fm], Ks, vm, image_size=IMAGE)

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5, fast_mode=True)


def test_attn_drop_only_in_training():
    """attn_drop changes the output in training mode and is inactive in eval mode."""
    cfg = MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2, attn_drop=0.5)
    m = _module(cfg, torch.float32, "cpu")
    Ks, vm = _cameras(torch.float32, "cpu")
    feats, means, scales, quats = _queries(6, 8, torch.float32, "cpu")
    fmap = [torch.randn(3, 8, 6, 8)]
    a = m(feats, means, scales, quats, fmap, Ks, vm, image_size=IMAGE)
    torch.testing.assert_close(a, m(feats, means, scales, quats, fmap, Ks, vm, image_size=IMAGE))
    m.train()
    assert not torch.allclose(a, m(feats, means, scales, quats, fmap, Ks, vm, image_size=IMAGE))


@pytest.mark.parametrize(
    "kwargs,field",
    [({"num_groups": 3}, "num_groups"), ({"residual": "mul"}, "residual"), ({"attn_drop": 1.0}, "attn_drop"),
     ({"num_learnable": -1}, "num_learnable"), ({"depth_eps": 0.0}, "depth_eps"), ({"sampler": "cuda"}, "sampler"),
     ({"key_points": "cuda"}, "key_points")],
)
def test_bad_config_names_field(kwargs, field):
    """Invalid config values raise an error naming the field."""
    with pytest.raises((ValueError, TypeError), match=field):
        MultiViewDeformableAttentionConfig(**kwargs)


def test_bad_inputs_name_argument():
    """Wrong shapes, level counts and image sizes raise errors naming the argument."""
    m = MultiViewDeformableAttention(MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2))
    Ks, vm = _cameras(torch.float32, "cpu")
    feats, means, scales, quats = _queries(2, 8, torch.float32, "cpu")
    fmap = [torch.randn(3, 8, 6, 8)]
    with pytest.raises(ValueError, match="quats_wxyz"):
        m(feats, means, scales, quats[:, :3], fmap, Ks, vm, image_size=IMAGE)
    with pytest.raises(ValueError, match="feature_maps"):
        m(feats, means, scales, quats, fmap * 2, Ks, vm, image_size=IMAGE)
    with pytest.raises(ValueError, match=r"feature_maps\[0\]"):
        m(feats, means, scales, quats, [torch.randn(2, 8, 6, 8)], Ks, vm, image_size=IMAGE)
    with pytest.raises(ValueError, match="image_size"):
        m(feats, means, scales, quats, fmap, Ks, vm, image_size=(30,))
    with pytest.raises(TypeError, match="config"):
        MultiViewDeformableAttention(nn.Linear(2, 2))


def test_value_channels_projection():
    """value_channels != embed_dims adds a 1x1 projection: equal to attending the projected maps."""
    cfg = MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2, value_channels=5)
    m = _module(cfg, torch.float64, "cpu")
    Ks, vm = _cameras(torch.float64, "cpu")
    feats, means, scales, quats = _queries(3, 8, torch.float64, "cpu")
    fmap = torch.randn(3, 5, 6, 8, dtype=torch.float64)
    out = m(feats, means, scales, quats, [fmap], Ks, vm, image_size=IMAGE)
    projected = m.aggregation.value_proj(fmap)
    plain = MultiViewDeformableAttention(MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2)).double().eval()
    unexpected = plain.load_state_dict(m.state_dict(), strict=False).unexpected_keys
    assert sorted(unexpected) == ["aggregation.value_proj.bias", "aggregation.value_proj.weight"]
    torch.testing.assert_close(out, plain(feats, means, scales, quats, [projected], Ks, vm, image_size=IMAGE))
    with pytest.raises(ValueError, match=r"feature_maps\[0\]"):
        MultiViewDeformableAttention(cfg)(feats.float(), means.float(), scales.float(), quats.float(),
                                          [projected.float()], Ks.float(), vm.float(), image_size=IMAGE)


def test_sample_multiview_equals_the_dense_read_values_and_gradients(device):
    """The pair-sparse read equals reading every (view, level, point) and weighting it (the dense formula),
    values and gradients of maps, coordinates and weights, with most (query, view) pairs at weight 0."""
    torch.manual_seed(3)
    V, Q, P, G, C, L = 3, 7, 4, 2, 6, 2
    maps = [torch.randn(V, C, 5 + l, 9, dtype=torch.float64, device=device, requires_grad=True) for l in range(L)]
    uvn = (torch.rand(V, Q, P, 2, dtype=torch.float64, device=device) * 1.4 - 0.2).requires_grad_(True)
    w = torch.rand(Q, V, L, P, G, dtype=torch.float64, device=device)
    w = (w * (torch.rand(Q, V, 1, 1, 1, device=device) < 0.4)).requires_grad_(True)  # ~60 % of pairs unseen

    def dense(maps, uvn, w):
        grid = (2.0 * uvn - 1.0).clamp(-2.0, 2.0)
        out = 0
        for l, fmap in enumerate(maps):
            s = torch.nn.functional.grid_sample(fmap, grid, align_corners=False)  # [V, C, Q, P]
            s = s.reshape(V, G, C // G, Q, P)
            out = out + (s * w[:, :, l].permute(1, 3, 0, 2)[:, :, None]).sum((0, 4))  # [G, C/G, Q]
        return out.permute(2, 0, 1).reshape(Q, C)

    got, ref = sample_multiview(maps, uvn, w), dense(maps, uvn, w)
    torch.testing.assert_close(got, ref)
    cot = torch.randn_like(ref)
    g1 = torch.autograd.grad((got * cot).sum(), [*maps, uvn, w])
    g2 = torch.autograd.grad((ref * cot).sum(), [*maps, uvn, w])
    for a, b in zip(g1[:-1], g2[:-1]):
        torch.testing.assert_close(a, b)
    seen = w.detach() != 0  # a weight that is exactly 0 is not read, so its own gradient is not formed ...
    torch.testing.assert_close(g1[-1][seen], g2[-1][seen])
    # ... which changes nothing upstream: through the masked softmax such weights get no gradient either way
    logits = torch.randn(Q, V, L, P, G, dtype=torch.float64, device=device, requires_grad=True)
    mask = (w.detach() != 0).expand_as(logits)
    outs = [f(maps, uvn, masked_joint_softmax(logits, mask)) for f in (sample_multiview, dense)]
    ga, gb = (torch.autograd.grad((o * cot).sum(), logits)[0] for o in outs)
    torch.testing.assert_close(ga, gb)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-11)])
@pytest.mark.parametrize("residual,levels", [("add", 2), ("cat", 1)])
def test_warp_sampler_equals_torch_sampler(device, dtype, tol, residual, levels):
    """sampler=warp gives sampler=torch's output and input / parameter gradients (partial masking, a far query)."""
    kw = dict(embed_dims=8, num_groups=2, num_levels=levels, num_learnable=2, learnable_scale=3.0, residual=residual)
    m_torch = _module(MultiViewDeformableAttentionConfig(**kw), dtype, device)
    m_warp = MultiViewDeformableAttention(MultiViewDeformableAttentionConfig(**kw, sampler="warp")).to(device, dtype)
    m_warp.load_state_dict(m_torch.state_dict())
    assert m_warp.config.sampler is Sampler.WARP and m_torch.config.sampler is Sampler.TORCH
    Ks, vm = _cameras(dtype, device)
    feats, means, scales, quats = _queries(6, 8, dtype, device, far=1)
    maps = [torch.randn(3, 8, h, w, dtype=dtype, device=device) for h, w in ((6, 8), (3, 4))[:levels]]
    pos = torch.randn(6, 8, dtype=dtype, device=device)
    cot = torch.randn(6, m_torch.config.out_dims, dtype=dtype, device=device)
    results = []
    for m in (m_torch, m_warp):
        inputs = [t.detach().clone().requires_grad_(True) for t in (feats, means, scales, quats, *maps)]
        out = m(*inputs[:4], inputs[4:], Ks, vm, image_size=IMAGE, pos_embed=pos)
        results.append((out, torch.autograd.grad(out, inputs + list(m.parameters()), cot)))
    (a, ga), (b, gb) = results
    torch.testing.assert_close(b, a, atol=tol, rtol=tol)
    names = ["features", "means", "scales", "quats"] + [f"map{i}" for i in range(levels)]
    names += [n for n, _ in m_torch.named_parameters()]
    for name, x, y in zip(names, ga, gb):
        torch.testing.assert_close(y, x, atol=tol, rtol=tol, msg=name)
    assert ga[names.index("aggregation.weights_fc.weight")].abs().max() > 0  # the weights' gradient is exercised


def test_sampler_is_set_from_a_preset_override():
    """``model.completion.attention.sampler=warp`` reaches every completion block through the config machinery."""
    from focusgs_warp.config import ConfigError
    from focusgs_warp.presets import run_preset

    cfg = run_preset("focusgs", "tiny", ["model.completion.attention.sampler=warp"])
    assert cfg.model.completion.attention.sampler is Sampler.WARP
    assert run_preset("focusgs", "tiny").model.completion.attention.sampler is Sampler.TORCH
    with pytest.raises(ConfigError, match="model.completion.attention.sampler"):
        run_preset("focusgs", "tiny", ["model.completion.attention.sampler=triton"])


@pytest.mark.parametrize("sampler", ["torch", "warp"])
@pytest.mark.parametrize("num_learnable,residual,camera", [(2, "add", True), (0, "cat", False)])
def test_warp_key_points_equal_torch_key_points(device, sampler, num_learnable, residual, camera):
    """key_points=warp gives key_points=torch's output, input and parameter gradients (float64; partial masking,
    points behind a camera, a far query), for both samplers."""
    kw = dict(embed_dims=8, num_groups=2, num_levels=2, num_learnable=num_learnable, learnable_scale=3.0,
              residual=residual, use_camera_embed=camera, num_cams=3, sampler=sampler)
    m_torch = _module(MultiViewDeformableAttentionConfig(**kw), torch.float64, device)
    m_warp = MultiViewDeformableAttention(MultiViewDeformableAttentionConfig(**kw, key_points="warp"))
    m_warp = m_warp.to(device, torch.float64).eval()
    m_warp.load_state_dict(m_torch.state_dict())
    assert m_warp.config.key_points is KeyPointBackend.WARP and m_torch.config.key_points is KeyPointBackend.TORCH
    Ks, vm = _cameras(torch.float64, device)
    vm[2] = look_at_viewmat((0.2, 0.1, 0.0), (-1.0, 0.0, 0.0), dtype=torch.float64).to(device)  # among the queries
    feats, means, scales, quats = _queries(6, 8, torch.float64, device, far=1)
    maps = [torch.randn(3, 8, h, w, dtype=torch.float64, device=device) for h, w in ((6, 8), (3, 4))]
    pos = torch.randn(6, 8, dtype=torch.float64, device=device)
    cot = torch.randn(6, m_torch.config.out_dims, dtype=torch.float64, device=device)
    _, mask = project_to_unit(m_torch.key_points(feats, means, scales, quats), Ks, vm, image_size=IMAGE, eps=1e-5)
    assert mask.any() and not mask.all()
    results = []
    for m in (m_torch, m_warp):
        inputs = [t.detach().clone().requires_grad_(True) for t in (feats, means, scales, quats, *maps)]
        out = m(*inputs[:4], inputs[4:], Ks, vm, image_size=IMAGE, pos_embed=pos)
        results.append((out, torch.autograd.grad(out, inputs + list(m.parameters()), cot)))
    (a, ga), (b, gb) = results
    torch.testing.assert_close(b, a, atol=1e-11, rtol=1e-11)
    names = ["features", "means", "scales", "quats", "map0", "map1"] + [n for n, _ in m_torch.named_parameters()]
    for name, x, y in zip(names, ga, gb):
        torch.testing.assert_close(y, x, atol=1e-10, rtol=1e-10, msg=name)
    assert ga[1].abs().max() > 0 and ga[3].abs().max() > 0  # the key points' gradients are exercised
    if num_learnable:
        assert ga[names.index("learnable_fc.weight")].abs().max() > 0


def test_warp_key_points_under_bf16_autocast():
    """key_points=warp runs inside bf16 autocast (the learned offsets come in bf16) with finite float32 gradients."""
    cfg = MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2, num_learnable=2, key_points="warp")
    m = _module(cfg, torch.float32, "cpu")
    Ks, vm = _cameras(torch.float32, "cpu")
    feats, means, scales, quats = _queries(5, 8, torch.float32, "cpu")
    means.requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(feats, means, scales, quats, [torch.randn(3, 8, 6, 8)], Ks, vm, image_size=IMAGE)
    out.float().square().sum().backward()
    assert means.grad.dtype == torch.float32 and torch.isfinite(means.grad).all() and means.grad.abs().max() > 0
    assert torch.isfinite(m.learnable_fc.weight.grad).all()


def test_aggregation_takes_key_points_or_a_projection():
    """MultiViewAggregation(key_points) equals MultiViewAggregation(None, projection=project_to_unit(key_points))."""
    cfg = MultiViewDeformableAttentionConfig(embed_dims=8, num_groups=2)
    agg = MultiViewAggregation(cfg, num_points=4).double().eval()
    with torch.no_grad():
        agg.weights_fc.weight.normal_(0.0, 0.4)
    Ks, vm = _cameras(torch.float64, "cpu")
    feats = torch.randn(3, 8, dtype=torch.float64)
    pts = torch.rand(3, 4, 3, dtype=torch.float64) * 2 - 1
    fmap = [torch.randn(3, 8, 6, 8, dtype=torch.float64)]
    a = agg(feats, pts, fmap, Ks, vm, image_size=IMAGE)
    proj = project_to_unit(pts, Ks, vm, image_size=IMAGE, eps=cfg.depth_eps)
    torch.testing.assert_close(agg(feats, None, fmap, Ks, vm, image_size=IMAGE, projection=proj), a, rtol=0, atol=0)
    for bad in (dict(key_points=pts, projection=proj), dict(key_points=None)):
        with pytest.raises(ValueError, match="key_points"):
            agg(feats, bad.pop("key_points"), fmap, Ks, vm, image_size=IMAGE, **bad)


def test_key_points_is_set_from_a_preset_override():
    """``model.completion.attention.key_points=warp`` reaches every completion block; a FocusGS forward and backward
    with it runs and matches the default's within float32 rounding."""
    from tiny_model import tiny_config, tiny_sample

    from focusgs_warp.config import ConfigError
    from focusgs_warp.model.focusgs import FocusGS
    from focusgs_warp.presets import run_preset

    cfg = run_preset("focusgs", "tiny", ["model.completion.attention.key_points=warp"])
    assert cfg.model.completion.attention.key_points is KeyPointBackend.WARP
    assert run_preset("focusgs", "tiny").model.completion.attention.key_points is KeyPointBackend.TORCH
    with pytest.raises(ConfigError, match="model.completion.attention.key_points"):
        run_preset("focusgs", "tiny", ["model.completion.attention.key_points=triton"])
    import dataclasses

    base = tiny_config("focusgs", n_queries=100)
    comp = base.completion
    warp_cfg = dataclasses.replace(base, completion=dataclasses.replace(
        comp, attention=dataclasses.replace(comp.attention, key_points="warp")))
    outs = []
    for c in (base, warp_cfg):
        torch.manual_seed(0)
        model = FocusGS(c).train()
        recon = model(tiny_sample(), generator=torch.Generator().manual_seed(0))
        recon.gaussians.means.square().sum().backward()
        block = model.completion.blocks[0].attention
        outs.append((recon.gaussians.means.detach(), block.aggregation.weights_fc.weight.grad))
    assert all(b.attention.config.key_points is KeyPointBackend.WARP for b in FocusGS(warp_cfg).completion.blocks)
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(outs[1][1], outs[0][1], rtol=1e-3, atol=1e-4)
