"""Tests for focusgs_warp.model.completion (targeted structure completion)."""

import pytest
import torch
from torch import nn

from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.model.completion import CompletionConfig, TargetedCompletion
from focusgs_warp.model.deformable_attention import MultiViewDeformableAttentionConfig
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.ops.sparse_conv import SparseConv3d

IMAGE = (30, 40)
C = 16


class _VoxelMean(nn.Module):
    """Pure-torch stand-in for the sparse conv: Linear of the mean feature of each query's voxel."""

    def __init__(self, channels, kernel_size, voxel_size):
        super().__init__()
        self.voxel_size = voxel_size
        self.lin = nn.Linear(channels, channels)

    def forward(self, positions, features):
        keys = torch.floor(positions.detach() / self.voxel_size).long()
        _, inv = torch.unique(keys, dim=0, return_inverse=True)
        M = int(inv.max()) + 1 if inv.numel() else 0
        sums = features.new_zeros(M, features.shape[1]).index_add(0, inv, features)
        counts = features.new_zeros(M).index_add(0, inv, torch.ones_like(features[:, 0]))
        return self.lin(sums[inv] / counts[inv, None])


def _config(**kw):
    residual = kw.pop("residual", "cat")
    att = MultiViewDeformableAttentionConfig(embed_dims=C, num_groups=2, num_learnable=2, residual=residual)
    base = dict(n_queries=64, n_blocks=2, embed_dims=C, voxel_size=0.5, attention=att)
    base.update(kw)
    return CompletionConfig(**base)


def _scene(device, Q=24):
    eyes = [(4.0, 0.0, 0.5), (0.0, 4.0, 0.0), (-3.0, -3.0, 1.0)]
    vm = torch.stack([look_at_viewmat(e, (0.0, 0.0, 0.0)) for e in eyes]).to(device)
    Ks = torch.tensor([[30.0, 0, 20.0], [0, 28.0, 15.0], [0, 0, 1]]).repeat(3, 1, 1).to(device)
    anchors = (torch.rand(Q, 3) * 2 - 1).to(device)
    maps = [torch.randn(3, C, 8, 10, device=device)]
    return anchors, maps, Ks, vm


def _run(m, anchors, maps, Ks, vm, **kw):
    return m(anchors, maps, Ks, vm, image_size=IMAGE, **kw)


def test_shapes_ranges_and_union(device):
    """Q anchors give Q valid Gaussians per block (real sparse conv), and the union puts the base first."""
    m = TargetedCompletion(_config()).to(device)
    assert isinstance(m.blocks[0].self_context.convs[0], SparseConv3d)
    anchors, maps, Ks, vm = _scene(device)
    base = Gaussians(means=torch.zeros(5, 3, device=device), quats=torch.ones(5, 4, device=device),
                     scales=torch.ones(5, 3, device=device), opacities=torch.ones(5, device=device),
                     colors=torch.ones(5, 3, device=device))
    out = _run(m, anchors, maps, Ks, vm, base=base)
    g = out.gaussians
    assert g.count == 24 and len(out.blocks) == 2 and out.features.shape == (24, C)
    assert out.union.count == 29 and torch.equal(out.union.means[:5], base.means)
    assert ((g.opacities > 0) & (g.opacities < 1)).all() and ((g.colors > 0) & (g.colors < 1)).all()
    assert (g.scales >= 0.02).all() and (g.scales <= 1.0).all()
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(24, device=device))
    unit = torch.tensor([2.0, 2.0, 0.5], device=device)
    assert ((g.means - anchors).abs() <= unit).all()


def test_cumulative_mean_update_bound():
    """With cumulative updates the mean moves at most n_blocks * unit_xyz from its anchor."""
    m = TargetedCompletion(_config(mean_update="cumulative", unit_xyz=(0.1, 0.1, 0.1)), self_context_factory=_VoxelMean)
    with torch.no_grad():  # push tanh towards saturation so the bound is exercised
        for block in m.blocks:
            block.compensation.head.bias[0:3] = 3.0
    anchors, maps, Ks, vm = _scene("cpu")
    out = _run(m, anchors, maps, Ks, vm)
    d1 = (out.blocks[0].means - anchors).abs()
    d2 = (out.gaussians.means - anchors).abs()
    assert (d1 <= 0.1).all() and (d2 <= 0.2 + 1e-6).all() and (d2 > 0.1).any()


@pytest.mark.parametrize("self_ctx,cross", [(True, True), (False, True), (True, False), (False, False)])
def test_ablation_flags_switch_parts_off(self_ctx, cross):
    """use_self_context / use_cross_view remove the sparse conv / attention and their influence."""
    cfg = _config(use_self_context=self_ctx, use_cross_view=cross)
    m = TargetedCompletion(cfg, self_context_factory=_VoxelMean).eval()
    names = [n for n, _ in m.named_parameters()]
    assert any("self_context" in n for n in names) == self_ctx
    assert any("attention" in n for n in names) == cross
    anchors, maps, Ks, vm = _scene("cpu")
    anchors[0] = torch.tensor([0.25, 0.25, 0.25])  # queries 0 and 1 share the voxel [0, 0.5)^3
    anchors[1] = torch.tensor([0.30, 0.20, 0.25])
    ref = _run(m, anchors, maps, Ks, vm).gaussians.means
    other_maps = [maps[0] + torch.randn_like(maps[0])]
    changed_maps = not torch.allclose(ref, _run(m, anchors, other_maps, Ks, vm).gaussians.means)
    assert changed_maps == cross
    moved = anchors.clone()
    moved[1] = torch.tensor([0.4, 0.4, 0.1])  # same voxel, new position: query 0's own inputs are unchanged
    changed_neighbour = not torch.allclose(ref[0], _run(m, moved, maps, Ks, vm).gaussians.means[0])
    assert changed_neighbour == self_ctx


@pytest.mark.parametrize("factory", [None, _VoxelMean], ids=["sparse_conv", "stand_in"])
def test_gradients_reach_every_parameter(factory):
    """A loss on every block's Gaussians sends a nonzero gradient to every parameter tensor."""
    m = TargetedCompletion(_config(), self_context_factory=factory)
    with torch.no_grad():  # weights_fc starts at zero, which blocks the camera-encoder gradient at init
        for block in m.blocks:
            block.attention.aggregation.weights_fc.weight.normal_(0, 0.1)
    anchors, maps, Ks, vm = _scene("cpu")
    out = _run(m, anchors, maps, Ks, vm)
    loss = sum(g.means.sum() + g.scales.sum() + g.quats.sum() + g.opacities.sum() + g.colors.sum() for g in out.blocks)
    loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_determinism_with_seed():
    """Same seed -> same parameters and bit-identical outputs."""
    anchors, maps, Ks, vm = _scene("cpu")
    outs = []
    for _ in range(2):
        torch.manual_seed(7)
        m = TargetedCompletion(_config())
        outs.append(_run(m, anchors, maps, Ks, vm).gaussians)
    for f in ("means", "quats", "scales", "opacities", "colors"):
        assert torch.equal(getattr(outs[0], f), getattr(outs[1], f)), f


def test_table_embedding_and_empty_queries():
    """The table embedding takes at most n_queries anchors; zero anchors give zero Gaussians."""
    m = TargetedCompletion(_config(query_embedding="table", n_queries=10), self_context_factory=_VoxelMean)
    anchors, maps, Ks, vm = _scene("cpu")
    assert _run(m, anchors[:10], maps, Ks, vm).gaussians.count == 10
    with pytest.raises(ValueError, match="anchors"):
        _run(m, anchors, maps, Ks, vm)
    assert _run(m, anchors[:0], maps, Ks, vm).gaussians.count == 0


@pytest.mark.parametrize(
    "kwargs,field",
    [({"sparse_kernel": 4}, "sparse_kernel"), ({"n_blocks": 0}, "n_blocks"), ({"voxel_size": -1.0}, "voxel_size"),
     ({"mean_update": "sideways"}, "mean_update"), ({"query_embedding": "x"}, "query_embedding"),
     ({"scale_range": (0.5, 0.1)}, "scale_range"), ({"unit_xyz": (1.0, 1.0)}, "unit_xyz"),
     ({"init_opacity": 1.0}, "init_opacity"), ({"embed_dims": 32}, "attention.embed_dims"),
     ({"attention": {"embed_dims": 16, "bogus": 1}}, "attention")],
)
def test_bad_config_names_field(kwargs, field):
    """Invalid config values raise an error naming the field."""
    with pytest.raises((ValueError, TypeError), match=field):
        _config(**kwargs)


def test_attention_config_from_dict():
    """A nested attention dict is converted to its config dataclass."""
    cfg = CompletionConfig(embed_dims=16, attention={"embed_dims": 16, "num_groups": 2})
    assert isinstance(cfg.attention, MultiViewDeformableAttentionConfig) and cfg.attention.num_groups == 2
