"""Tests of focusgs_warp.model.pixel_branch: shapes, counts, ray geometry, gradients, configs."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from focusgs_warp.geometry import look_at_viewmat, project_points
from focusgs_warp.model.backbone import Backbone, BackboneConfig
from focusgs_warp.model.pixel_branch import CrossViewAttention, PixelBranch, PixelBranchConfig

V, H, W = 6, 32, 48


LIGHT = PixelBranchConfig(in_channels=64, channels=32, unet_channels=(32, 48, 64), attn_sr_ratios=(0, 4, 2),
                          num_heads=2, norm_groups=8)
"""A CPU-sized branch (the cpu scale's widths, without its depth residual): C = 32, attention on the two
coarse levels."""


def _tiny(**change) -> PixelBranchConfig:
    """A test-sized branch (smaller than LIGHT): widths (16, 24), attention on level 1."""
    base = dict(in_channels=64, channels=16, unet_channels=(16, 24), attn_sr_ratios=(0, 2), num_heads=2,
                norm_groups=4)
    return PixelBranchConfig(**{**base, **change})


def _cameras(v: int = V, h: int = H, w: int = W, device="cpu"):
    """A ring of outward-looking cameras 1.5 m above the ground (driving-like), Ks at h x w."""
    mats = []
    for i in range(v):
        a = 2 * math.pi * i / v
        eye = (0.3 * math.cos(a), 0.3 * math.sin(a), 1.5)
        mats.append(look_at_viewmat(eye, (10 * math.cos(a), 10 * math.sin(a), 1.5)))
    K = torch.tensor([[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]])
    return K.expand(v, 3, 3).contiguous().to(device), torch.stack(mats).to(device)


def _inputs(cfg: PixelBranchConfig, device="cpu", v: int = V):
    Ks, viewmats = _cameras(v, device=device)
    gen = torch.Generator().manual_seed(7)
    feats = torch.randn(v, cfg.in_channels, H // 4, W // 4, generator=gen).to(device)
    pseudo = (1.0 + 30.0 * torch.rand(v, H, W, generator=gen)).to(device)
    conf = torch.rand(v, H, W, generator=gen).to(device)
    return dict(features=feats, Ks=Ks, viewmats=viewmats, height=H, width=W, pseudo_depth=pseudo, pseudo_conf=conf)


def test_shapes_counts_and_activations(device):
    """One Gaussian per pixel, outputs of the documented shapes and activation ranges."""
    cfg = LIGHT
    model = PixelBranch(cfg).to(device)
    out = model(**_inputs(cfg, device))
    g = out.gaussians
    assert g.count == V * H * W == PixelBranch.gaussian_count(V, H, W)
    assert tuple(out.depth.shape) == (V, H, W) and tuple(out.offsets.shape) == (V, H, W, 3)
    assert tuple(out.features.shape) == (V, cfg.unet_channels[0], H, W)
    assert bool(((g.opacities > 0) & (g.opacities < 1)).all()) and bool(((g.colors > 0) & (g.colors < 1)).all())
    assert bool((g.scales > 0).all())
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(g.count, device=device))


def test_count_at_224x400_without_backbone():
    """At 6 x 224 x 400 the branch emits 537,600 Gaussians (tiny widths, random stride-4 features)."""
    cfg = PixelBranchConfig(in_channels=4, channels=4, unet_channels=(4,), attn_sr_ratios=(0,), num_heads=1,
                            norm_groups=2, use_depth_init=False)
    Ks, viewmats = _cameras(6, 224, 400)
    with torch.no_grad():
        out = PixelBranch(cfg)(torch.randn(6, 4, 56, 100), Ks=Ks, viewmats=viewmats, height=224, width=400)
    assert out.gaussians.count == 537_600 == PixelBranch.gaussian_count(6, 224, 400)


def test_depth_init_places_centres_at_pseudo_depth(device):
    """Row (b): mu - delta projects to its own pixel centre at exactly the pseudo-depth."""
    cfg = _tiny(use_depth_init=True)
    inputs = _inputs(cfg, device)
    out = PixelBranch(cfg).to(device)(**inputs)
    torch.testing.assert_close(out.depth, inputs["pseudo_depth"])
    base = (out.gaussians.means.reshape(V, H, W, 3) - out.offsets).reshape(V, H * W, 3)
    uv, z, _ = project_points(base, inputs["Ks"], inputs["viewmats"])
    own = torch.arange(V, device=device)
    uv, z = uv[own, own], z[own, own]  # each view's points in its own camera
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    torch.testing.assert_close(uv, torch.stack([u, v], -1).reshape(1, -1, 2).expand(V, -1, -1).to(device),
                               atol=2e-3, rtol=0)
    torch.testing.assert_close(z, inputs["pseudo_depth"].reshape(V, -1), atol=1e-3, rtol=1e-5)


def test_depth_residual_is_bounded():
    """With depth_residual the depth stays within exp(+-depth_residual_max) of the pseudo-depth."""
    cfg = _tiny(depth_residual=True)
    inputs = _inputs(cfg)
    model = PixelBranch(cfg)
    with torch.no_grad():
        model.head[-1].bias[-1] = 50.0  # saturate the residual channel
        ratio = model(**inputs).depth / inputs["pseudo_depth"]
    assert float(ratio.max()) <= math.exp(cfg.depth_residual_max) * (1 + 1e-5)
    assert float(ratio.min()) > 1.0


def test_predicted_depth_without_init():
    """Row (a): depth = near + scale * softplus(x) > near, ignores pseudo-depth, and varies per pixel."""
    cfg = _tiny(use_depth_init=False)
    inputs = _inputs(cfg)
    del inputs["pseudo_depth"], inputs["pseudo_conf"]
    with torch.no_grad():
        depth = PixelBranch(cfg)(**inputs).depth
    assert bool((depth > cfg.depth_near).all()) and float(depth.std()) > 0


def test_cross_view_attention_mixes_views():
    """With attention, changing view 1's features changes view 0's Gaussians; without, it does not."""
    for srs, mixes in (((0, 2), True), ((0, 0), False)):
        cfg = _tiny(attn_sr_ratios=srs)
        model = PixelBranch(cfg).eval()
        inputs = _inputs(cfg)
        with torch.no_grad():
            a = model(**inputs).gaussians.means[: H * W]
            inputs["features"][1] += 1.0
            b = model(**inputs).gaussians.means[: H * W]
        assert (not torch.equal(a, b)) == mixes


def test_cross_view_attention_matches_naive_softmax():
    """The attention block (sr=1) equals a hand-written softmax attention over all views' tokens."""
    torch.manual_seed(0)
    blk = CrossViewAttention(8, heads=2, sr=1)
    x = torch.randn(3, 8, 2, 5)
    t = x.permute(0, 2, 3, 1).reshape(-1, 8)
    y = blk.norm1(t)
    q, (k, v) = blk.q(y), blk.kv(y).chunk(2, dim=-1)
    heads = []
    for h in range(2):
        s = slice(4 * h, 4 * h + 4)
        att = torch.softmax(q[:, s] @ k[:, s].T / 2.0, dim=-1)
        heads.append(att @ v[:, s])
    t = t + blk.proj(torch.cat(heads, dim=-1))
    t = t + blk.ffn(blk.norm2(t))
    torch.testing.assert_close(blk(x), t.reshape(3, 2, 5, 8).permute(0, 3, 1, 2), atol=1e-5, rtol=1e-5)


def test_spatial_reduction_handles_odd_sizes():
    """PVT reduction pads sizes that are not multiples of sr and keeps the token grid."""
    blk = CrossViewAttention(8, heads=2, sr=4)
    assert tuple(blk(torch.randn(2, 8, 5, 7)).shape) == (2, 8, 5, 7)


@pytest.mark.parametrize("use_depth_init, residual", [(False, False), (True, True)])
def test_gradients_reach_every_parameter(use_depth_init, residual):
    """Backbone + branch: every parameter gets a non-zero gradient from the Gaussians and features."""
    torch.manual_seed(0)
    backbone = Backbone(BackboneConfig(name="resnet18", fpn_channels=64, frozen_bn=False))
    cfg = _tiny(use_depth_init=use_depth_init, depth_residual=residual, attn_sr_ratios=(2, 2))
    branch = PixelBranch(cfg)
    inputs = _inputs(cfg)
    inputs["features"] = backbone(torch.rand(V, H, W, 3))[0]
    out = branch(**inputs)
    g = out.gaussians
    loss = sum((t * torch.randn_like(t)).sum() for t in (g.means, g.quats, g.scales, g.opacities, g.colors))
    (loss + (out.depth * torch.randn_like(out.depth)).sum()).backward()
    for name, p in [*backbone.named_parameters(), *branch.named_parameters()]:
        if name.startswith(("fpn.layer_blocks.1", "fpn.layer_blocks.2", "fpn.layer_blocks.3")):
            continue  # output convs of the stride-8..32 levels: used by the completion module, not here
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_determinism_with_seed(device):
    """Same seed -> same parameters and bitwise-identical (CPU) outputs."""
    cfg = _tiny()
    outs = []
    for _ in range(2):
        torch.manual_seed(42)
        model = PixelBranch(cfg).to(device)
        outs.append(model(**_inputs(cfg, device)).gaussians.means)
    tol = {"rtol": 0, "atol": 0} if device.type == "cpu" else {}
    torch.testing.assert_close(outs[0], outs[1], **tol)


def test_grad_checkpointing_matches_plain():
    """Gradient checkpointing gives the same outputs and gradients."""
    cfg = _tiny()
    torch.manual_seed(1)
    plain = PixelBranch(cfg)
    ckpt = PixelBranch(PixelBranchConfig(**{**cfg.__dict__, "grad_checkpointing": True}))
    ckpt.load_state_dict(plain.state_dict())
    grads = []
    for model in (plain, ckpt):
        inputs = _inputs(cfg)
        inputs["features"].requires_grad_(True)
        model(**inputs).gaussians.means.square().sum().backward()
        grads.append(inputs["features"].grad)
    torch.testing.assert_close(grads[0], grads[1])


def test_compiled_unet_matches_eager_and_keeps_the_state_dict():
    """``compile`` runs the U-Net through torch.compile (dynamo; the "aot_eager" backend needs no C++ compiler):
    dynamo captures a graph, outputs and gradients match the eager branch, and the parameter names are the same,
    so checkpoints move between the two."""
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    cfg = _tiny()
    torch.manual_seed(1)
    plain = PixelBranch(cfg)
    compiled = PixelBranch(dataclasses.replace(cfg, compile="aot_eager"))
    assert list(compiled.state_dict()) == list(plain.state_dict())
    compiled.load_state_dict(plain.state_dict())
    outs, grads = [], []
    for model in (plain, compiled):
        inputs = _inputs(cfg)
        inputs["features"].requires_grad_(True)
        out = model(**inputs).gaussians
        out.means.square().sum().backward()
        outs.append(out.means.detach())
        grads.append(inputs["features"].grad)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] >= 1, "the U-Net did not go through dynamo"
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-6)
    torch._dynamo.reset()


@pytest.mark.parametrize(
    "change, field",
    [
        ({"unet_channels": ()}, "unet_channels"),
        ({"unet_channels": (32, 50)}, "unet_channels"),
        ({"attn_sr_ratios": (0, 4)}, "attn_sr_ratios"),
        ({"attn_sr_ratios": (0, -1, 2)}, "attn_sr_ratios"),
        ({"num_heads": 3}, "num_heads"),
        ({"channels": 0}, "channels"),
        ({"scale_base": 0.0}, "scale_base"),
        ({"depth_near": float("nan")}, "depth_near"),
        ({"use_depth_init": False, "depth_residual": True}, "depth_residual"),
        ({"use_depth_init": "yes"}, "use_depth_init"),
        ({"compile": "inductr"}, "compile"),
        ({"compile": True}, "compile"),
    ],
)
def test_bad_config_names_field(change, field):
    """Invalid config values raise an error naming the field."""
    with pytest.raises((ValueError, TypeError), match=field):
        PixelBranchConfig(**{**LIGHT.__dict__, **change})


def test_list_widths_become_tuples():
    """YAML-style lists are accepted and stored as tuples (the config stays hashable)."""
    cfg = PixelBranchConfig(unet_channels=[32, 64], attn_sr_ratios=[0, 2], num_heads=2, norm_groups=8)
    assert cfg.unet_channels == (32, 64) and hash(cfg)


def test_bad_inputs_name_argument():
    """Missing pseudo-depth, wrong feature width, bad camera ids and too many views are named."""
    cfg = _tiny()
    model = PixelBranch(cfg)
    inputs = _inputs(cfg)
    with pytest.raises(ValueError, match="pseudo_depth"):
        model(**{**inputs, "pseudo_depth": None})
    with pytest.raises(ValueError, match="features"):
        model(**{**inputs, "features": torch.randn(V, 3, 8, 12)})
    with pytest.raises(ValueError, match="camera_ids"):
        model(**inputs, camera_ids=torch.tensor([0, 1, 2, 3, 4, 6]))
    big = _inputs(cfg, v=7)
    with pytest.raises(ValueError, match="num_views"):
        model(**big)


def test_autocast_keeps_gaussians_full_precision():
    """Under bf16 autocast the Gaussians stay float32 and the ray part o + d r is exact."""
    cfg = _tiny()
    model = PixelBranch(cfg)
    inputs = _inputs(cfg)
    with torch.no_grad():
        ref = model(**inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(**inputs)
    g = out.gaussians
    assert {t.dtype for t in (g.means, g.quats, g.scales, g.opacities, g.colors, out.depth)} == {torch.float32}
    base = lambda o: o.gaussians.means.reshape(V, H, W, 3) - o.offsets  # noqa: E731
    torch.testing.assert_close(base(out), base(ref), atol=1e-5, rtol=1e-6)


def test_autocast_keeps_the_embedding_in_bf16():
    """Under bf16 autocast the full-resolution embedding (features, camera and ray embeddings, RGB skip, depth) is
    bf16 like the features, not promoted to fp32 by a table or a ray term; in fp32 it is fp32."""
    cfg = _tiny(rgb_skip=True)
    model = PixelBranch(cfg)
    inputs = _inputs(cfg)
    images = torch.rand(V, H, W, 3)
    args = (inputs["features"], inputs["Ks"], inputs["viewmats"], H, W, inputs["pseudo_depth"], inputs["pseudo_conf"],
            None, images)
    with torch.no_grad():
        assert model._embed(*args)[0].dtype == torch.float32
        with torch.autocast("cpu", dtype=torch.bfloat16):
            x = model._embed(*args)[0]
    assert x.dtype == torch.bfloat16 and x.shape == (V, cfg.channels + 2, H, W)


def test_per_view_attention_is_joint_attention_on_each_view_alone():
    """scope="view" equals the joint block run on each view by itself (same weights); views do not interact,
    while under "joint" a change in view 1 reaches view 0."""
    from focusgs_warp.model.pixel_branch import CrossViewAttention

    torch.manual_seed(0)
    joint = CrossViewAttention(16, 2, 2, "joint").eval()
    view = CrossViewAttention(16, 2, 2, "view").eval()
    view.load_state_dict(joint.state_dict())
    x = torch.randn(3, 16, 6, 10)
    with torch.no_grad():
        out = view(x)
        ref = torch.cat([joint(x[i:i + 1]) for i in range(3)])
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
        x2 = x.clone()
        x2[1] = torch.randn(16, 6, 10)
        assert torch.equal(view(x2)[0], out[0])
        assert not torch.allclose(joint(x2)[0], joint(x)[0])


def test_attn_scopes_config_is_validated_and_used_per_level():
    """attn_scopes has one entry per level from ("joint", "view"); the U-Net's blocks follow it."""
    from focusgs_warp.model.pixel_branch import CrossViewAttention, MultiViewUNet

    cfg = LIGHT
    with pytest.raises(ValueError, match="attn_scopes"):
        dataclasses.replace(cfg, attn_scopes=("view",))
    with pytest.raises(ValueError, match="attn_scopes"):
        dataclasses.replace(cfg, attn_scopes=("view", "all", "joint"))
    scoped = dataclasses.replace(cfg, attn_scopes=["joint", "view", "joint"])
    assert scoped.attn_scopes == ("joint", "view", "joint")
    unet = MultiViewUNet(8, scoped)
    blocks = [m for m in unet.down.modules() if isinstance(m, CrossViewAttention)]
    assert [b.scope for b in blocks] == ["view", "joint"]  # level 0 has no attention in the light config
    mid = [m for m in unet.mid.modules() if isinstance(m, CrossViewAttention)]
    assert [b.scope for b in mid] == ["joint"]


def test_rgb_skip_lets_the_full_resolution_image_reach_the_head():
    """rgb_skip: the same stride-4 features with a different image give different Gaussians (without the
    skip they cannot); the image is required and checked."""
    torch.manual_seed(0)
    cfg = _tiny(rgb_skip=True)
    model = PixelBranch(cfg).eval()
    inputs = _inputs(cfg)
    gen = torch.Generator().manual_seed(3)
    a, b = torch.rand(V, H, W, 3, generator=gen), torch.rand(V, H, W, 3, generator=gen)
    with torch.no_grad():
        colors_a = model(**inputs, images=a).gaussians.colors
        colors_b = model(**inputs, images=b).gaussians.colors
        plain = PixelBranch(_tiny()).eval()
        assert torch.equal(plain(**inputs, images=a).gaussians.colors, plain(**inputs, images=b).gaussians.colors)
    assert not torch.allclose(colors_a, colors_b)
    with pytest.raises(ValueError, match="images"):
        model(**inputs)
    with pytest.raises(ValueError, match="images"):
        model(**inputs, images=a[:, :-1])
