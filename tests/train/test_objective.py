"""Tests for focusgs_warp.train.objective (render + FocusGS loss) and a tiny overfit run."""

import dataclasses

import torch

from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.presets import preset
from focusgs_warp.train.losses import FocusGSLoss, LossConfig
from focusgs_warp.train.objective import Objective, volume_range_mask

from tiny_model import tiny_config, tiny_sample

NO_LPIPS = LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)


def test_objective_terms_for_focusgs_and_pixel_rows():
    """FocusGS gets full and masked comp terms; the pixel baseline only the full L1."""
    torch.manual_seed(0)
    sample = tiny_sample()
    obj = Objective(FocusGSLoss(NO_LPIPS))
    loss, scalars = obj(FocusGS(tiny_config("focusgs")).train(), sample)
    assert {"full_l1", "comp_l1", "comp_depth", "comp", "total"} <= set(scalars)
    assert scalars["count_completion"] == 200 and 0 < scalars["mask_fraction"] < 1
    loss.backward()
    loss2, scalars2 = obj(FocusGS(tiny_config("pixel_baseline")).train(), sample)
    assert set(k for k in scalars2 if not k.startswith("count")) == {"full_l1", "total"}
    assert torch.isfinite(loss2)


def test_learned_mask_head_is_trained_towards_the_oracle_mask():
    """The learned-mask row adds a BCE term whose gradient reaches the mask head; its mask feeds the queries."""
    torch.manual_seed(0)
    model = FocusGS(tiny_config("mask_learned")).train()
    loss, scalars = Objective(FocusGSLoss(NO_LPIPS))(model, tiny_sample())
    assert scalars["mask_bce"] > 0 and scalars["count_completion"] == 200
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.mask_head.parameters())


def test_volume_range_mask_keeps_points_inside_the_box():
    """A box around the rig keeps near pixels (4 m) and drops far ones (10 m) when it is 6 m wide."""
    sample = tiny_sample()
    m = volume_range_mask(sample, (-6.0, -6.0, -3.0, 6.0, 6.0, 5.0))
    near = sample.pseudo_depth < 5
    assert m[near].float().mean() > 0.9 and m[~near].float().mean() < 0.1


def test_tiny_overfit_loss_falls():
    """On one sample the FocusGS loss falls clearly within 20 CPU steps."""
    torch.manual_seed(0)
    sample = tiny_sample(height=32, width=48)
    cfg = dataclasses.replace(tiny_config("focusgs", n_queries=100))
    model = FocusGS(cfg).train()
    obj = Objective(FocusGSLoss(NO_LPIPS))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        loss, _ = obj(model, sample)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.75 * first, losses


def test_objective_runs_under_autocast_with_full_precision_gaussians():
    """Mixed precision (trainer.amp): under autocast every Gaussian set and the Warp ops stay in float32.

    CPU autocast (bfloat16) stands in for CUDA's float16 here: it makes the same layers emit reduced
    precision, which the float32/64-only Warp kernels (sparse conv, rasterizer) must never receive.
    """
    torch.manual_seed(0)
    sample = tiny_sample()
    obj = Objective(FocusGSLoss(NO_LPIPS))
    for row in ("focusgs", "omni_like"):
        model = FocusGS(tiny_config(row)).train()
        with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
            recon = model(sample)
            loss, _ = obj(model, sample)
        for name, part in recon.parts().items():
            assert part.means.dtype == torch.float32 and part.scales.dtype == torch.float32, (row, name)
        assert torch.isfinite(loss), row
        loss.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads), row


def _with_novel_view(sample):
    """The tiny sample with one extra target (a novel view between two cameras) after the 6 inputs."""
    from focusgs_warp.data.sample import Views
    from focusgs_warp.geometry import look_at_viewmat

    t = sample.targets
    vm = look_at_viewmat((0.5, 0.0, 1.5), (-4.0, 9.0, 1.5))[None]
    g = torch.Generator().manual_seed(7)
    targets = Views(images=torch.cat([t.images, torch.rand(1, t.height, t.width, 3, generator=g)]),
                    Ks=torch.cat([t.Ks, t.Ks[:1]]), viewmats=torch.cat([t.viewmats, vm]))
    return dataclasses.replace(sample, targets=targets, novel=[False] * 6 + [True])


def test_comp_loss_sees_novel_views_with_comp_views_targets():
    """comp_views="targets": G_comp's RGB terms depend on a novel view's image and send it gradient;
    comp_views="inputs" (the paper) never looks at it; "novel" looks at it and not at the re-rendered inputs.
    The depth term stays at the inputs."""
    torch.manual_seed(0)
    model = FocusGS(tiny_config("focusgs")).train()
    sample = _with_novel_view(tiny_sample())
    for views in ("inputs", "targets", "novel"):
        obj = Objective(FocusGSLoss(dataclasses.replace(NO_LPIPS, comp_views=views)))
        image = sample.targets.images.clone().requires_grad_(True)
        s = dataclasses.replace(sample, targets=dataclasses.replace(sample.targets, images=image))
        torch.manual_seed(1)
        terms = obj.terms(model, model(s, generator=torch.Generator().manual_seed(0)), s)
        (grad,) = torch.autograd.grad(terms["comp_l1"], image, allow_unused=True)
        grad = torch.zeros_like(image) if grad is None else grad
        novel, inputs = float(grad[6].abs().sum()), float(grad[:6].abs().sum())
        assert (novel > 0) == (views != "inputs"), views
        assert (inputs > 0) == (views == "targets"), views
        assert torch.isfinite(terms["comp_depth"])


def test_comp_render_union_takes_the_masked_terms_on_g_final():
    """comp_render="union": comp_l1 is the masked L1 of G_final (sky included) at the inputs, and it sends gradient
    to G_base; "alone" (the paper) renders G_comp alone, which G_base's means never touch."""
    import pytest

    from focusgs_warp.model.focusgs import render

    torch.manual_seed(0)
    model = FocusGS(tiny_config("focusgs")).train()
    sample = tiny_sample()
    for mode in ("alone", "union"):
        obj = Objective(FocusGSLoss(dataclasses.replace(NO_LPIPS, comp_render=mode)))
        recon = model(sample, generator=torch.Generator().manual_seed(0))
        terms = obj.terms(model, recon, sample)
        shown = recon.render(sample.inputs) if mode == "union" else render(recon.completion, sample.inputs)
        m = recon.mask[..., None].float()
        want = ((shown.rgb - sample.inputs.images).abs() * m).sum() / (3 * m.sum())
        torch.testing.assert_close(terms["comp_l1"], want)
        (grad,) = torch.autograd.grad(terms["comp_l1"], recon.base.means, allow_unused=True)
        assert (grad is not None and float(grad.abs().sum()) > 0) == (mode == "union"), mode
    with pytest.raises(ValueError, match="comp_render: 'union' .* comp_views='inputs'"):
        LossConfig(comp_render="union", comp_views="novel")

def test_comp_views_novel_needs_a_novel_target():
    """comp_views="novel" on a sample without novel targets is an error naming sample.novel."""
    import pytest

    model = FocusGS(tiny_config("focusgs")).train()
    sample = dataclasses.replace(tiny_sample(), novel=[False] * 6)
    obj = Objective(FocusGSLoss(dataclasses.replace(NO_LPIPS, comp_views="novel")))
    with pytest.raises(ValueError, match="sample.novel"):
        obj(model, sample)


def test_target_masks_follow_the_rendered_depth_and_holes():
    """Per-target masks: the manifold of the rendered expected depth plus the uncovered pixels."""
    from focusgs_warp.model.query_sources import manifold_mask
    from focusgs_warp.model.decoder import Render
    from focusgs_warp.train.objective import target_masks

    cfg = tiny_config("focusgs")
    depth = tiny_sample().pseudo_depth
    alpha = torch.ones_like(depth)
    alpha[0, :4, :4] = 0.1
    full = Render(rgb=torch.zeros(*depth.shape, 3), depth=depth * alpha, alpha=alpha, expected_depth=depth)
    masks = target_masks(cfg, full, tiny_sample().targets, volume=False)
    assert bool(masks[0, :4, :4].all())
    ed = depth.clone()
    expect = manifold_mask(ed, cfg.ambiguity)
    assert torch.equal(masks[1:], expect[1:])


def test_robust_depth_term_is_unweighted_and_ignores_holes():
    """comp_depth="robust": c log(1 + |e|/c) averaged over masked pixels with pseudo depth > 0, no confidence."""
    from focusgs_warp.train.losses import masked_depth_l1

    loss = FocusGSLoss(dataclasses.replace(NO_LPIPS, comp_depth="robust", comp_depth_scale=2.0))
    rgb = torch.rand(2, 4, 5, 3)
    depth = torch.full((2, 4, 5), 10.0)
    target = torch.full((2, 4, 5), 4.0)
    target[0, 0, 0] = 0.0  # a hole: left out
    mask = torch.ones(2, 4, 5, dtype=torch.bool)
    conf = torch.zeros(2, 4, 5)  # would zero a confidence-weighted term
    terms = loss(rgb, rgb, comp_rgb=rgb, comp_target_rgb=rgb, comp_depth=depth, comp_target_depth=target,
                 ambiguity_mask=mask, depth_weights=conf)
    expect = 2.0 * torch.log1p(torch.tensor(6.0 / 2.0))
    torch.testing.assert_close(terms["comp_depth"], expect)
    plain = masked_depth_l1(depth, target, mask, weights=conf)
    assert float(plain) == 0.0


def test_paper_scale_refuses_random_backbone_and_requires_lpips():
    """The paper run preset needs DINO weights (error otherwise) and makes LPIPS required."""
    import pytest

    from focusgs_warp.presets import run_preset

    cfg = run_preset("focusgs", "paper")
    assert cfg.loss.lpips_required and not cfg.model.backbone.allow_random_init
    with pytest.raises(ValueError, match="weights_path"):
        FocusGS(cfg.model)
    with pytest.raises(ValueError, match="comp_views"):
        LossConfig(comp_views="all")


def test_comp_off_last_switches_the_masked_terms_off_at_the_end():
    """loss.comp_off_last=3 of 10 steps: the comp terms are in the loss at step 6, out of it from step 7 on
    (the total is then the full L1 alone); without the run's progress the objective refuses to build."""
    import pytest

    cfg = dataclasses.replace(NO_LPIPS, comp_off_last=3)
    with pytest.raises(ValueError, match="progress"):
        Objective(FocusGSLoss(cfg))
    step = [6]
    obj = Objective(FocusGSLoss(cfg), progress=lambda: (step[0], 10))
    torch.manual_seed(0)
    model, sample = FocusGS(tiny_config("focusgs")).train(), tiny_sample()
    recon = model(sample, generator=torch.Generator().manual_seed(0))
    on = obj.terms(model, recon, sample)
    step[0] = 7
    off = obj.terms(model, recon, sample)
    assert "comp_l1" in on and float(on["total"]) > float(on["full_l1"])
    assert "comp_l1" not in off and torch.equal(off["total"], off["full_l1"])
    with pytest.raises(ValueError, match="comp_off_last"):
        LossConfig(comp_off_last=-1)


def _sky_sample():
    """The tiny sample with pseudo-depth sky (200 m) on the top rows, and its targets reordered as driving data's
    are (a novel view first, then the inputs in reverse order), so the term must match inputs to targets by pose."""
    sample = _with_novel_view(tiny_sample())
    pseudo = sample.pseudo_depth.clone()
    pseudo[:, :5] = 200.0
    pseudo[2, 5:9, :7] = 100.0  # exactly at sky_min_depth: sky
    pseudo[3, 5, :7] = 99.9  # just nearer: not sky
    order = [6, 5, 4, 3, 2, 1, 0]
    t = sample.targets
    targets = type(t)(images=t.images[order], Ks=t.Ks[order], viewmats=t.viewmats[order])
    return dataclasses.replace(sample, targets=targets, novel=[sample.novel[i] for i in order], pseudo_depth=pseudo)


def test_sky_alpha_term_is_the_bce_of_the_input_views_alpha_on_far_pseudo_depth():
    """sky_alpha_term: -log(1 - alpha) averaged over input pixels with pseudo depth >= sky_min_depth, each read
    from the target that re-renders that input (found by pose, not by order); compared with torch's BCE on
    pixels picked by hand."""
    import torch.nn.functional as F

    from focusgs_warp.model.decoder import Render
    from focusgs_warp.train.objective import sky_alpha_term

    sample = _sky_sample()
    g = torch.Generator().manual_seed(3)
    alpha = torch.rand(sample.targets.count, sample.targets.height, sample.targets.width, generator=g) * 0.98
    full = Render(rgb=torch.zeros(*alpha.shape, 3), depth=alpha, alpha=alpha, expected_depth=alpha)
    picked = []
    for i in range(6):  # input i is target 6 - i (the reversed order above); target 0 is the novel view
        sky = sample.pseudo_depth[i] >= 100.0
        picked.append(alpha[6 - i][sky])
    picked = torch.cat(picked)
    assert picked.numel() == 6 * 5 * 64 + 4 * 7  # the top rows, plus input 2's patch at exactly 100 m
    expect = F.binary_cross_entropy(picked, torch.zeros_like(picked))
    torch.testing.assert_close(sky_alpha_term(full, sample, 100.0), expect)
    assert float(sky_alpha_term(full, sample, 1000.0)) == 0.0  # no sky that far: a defined 0


def test_sky_term_enters_the_loss_and_needs_a_sky_and_the_inputs_among_the_targets():
    """loss.lambda_sky adds lambda * sky_alpha to the total and its gradient reaches the pixel branch; without
    model.sky it is an error naming loss.lambda_sky; with an input view missing from the targets one naming
    sample.targets."""
    import pytest

    from focusgs_warp.model.sky import SkyConfig

    cfg = dataclasses.replace(tiny_config("pixel_baseline"), sky=SkyConfig())
    torch.manual_seed(0)
    model, sample = FocusGS(cfg).train(), _sky_sample()
    recon = model(sample)
    plain = Objective(FocusGSLoss(NO_LPIPS)).terms(model, recon, sample)
    terms = Objective(FocusGSLoss(dataclasses.replace(NO_LPIPS, lambda_sky=0.5))).terms(model, recon, sample)
    assert "sky_alpha" not in plain and float(terms["sky_alpha"].detach()) > 0
    torch.testing.assert_close(terms["total"], plain["total"] + 0.5 * terms["sky_alpha"])
    terms["sky_alpha"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.pixel.head.parameters())
    obj = Objective(FocusGSLoss(dataclasses.replace(NO_LPIPS, lambda_sky=0.5)))
    no_sky = FocusGS(tiny_config("pixel_baseline")).train()
    with pytest.raises(ValueError, match="loss.lambda_sky"):
        obj(no_sky, sample)
    missing = dataclasses.replace(sample, targets=sample.targets.select([0, 1, 2]), novel=sample.novel[:3])
    with pytest.raises(ValueError, match="sample.targets"):
        obj(model, missing)
    with pytest.raises(ValueError, match="sample.novel"):
        obj(model, dataclasses.replace(sample, novel=[]))
    with pytest.raises(ValueError, match="sky_min_depth"):
        LossConfig(sky_min_depth=0.0)
    with pytest.raises(ValueError, match="lambda_sky"):
        LossConfig(lambda_sky=-1.0)


def test_sky_rgb_term_is_the_l1_of_the_sky_alone_on_far_pseudo_depth_and_trains_only_the_sky_head():
    """sky_rgb_term: mean |sky colour - input image| over the input pixels with pseudo depth >= sky_min_depth,
    checked against the sky's colour evaluated by hand on each pixel's ray; in the objective its gradient
    reaches the sky head and not the pixel branch's Gaussian head."""
    import math

    from focusgs_warp.model.sky import Sky, SkyConfig, sh_basis
    from focusgs_warp.train.objective import sky_rgb_term

    sample = _sky_sample()
    sky = Sky(coeffs=torch.randn(9, 3, generator=torch.Generator().manual_seed(5)), degree=2)
    errs = []
    for v in range(6):
        K, vm = sample.inputs.Ks[v].double(), sample.inputs.viewmats[v].double()
        R = vm[:3, :3]
        for y, x in (sample.pseudo_depth[v] >= 100.0).nonzero().tolist():
            ray_cam = torch.linalg.solve(K, torch.tensor([x + 0.5, y + 0.5, 1.0], dtype=torch.float64))
            d = R.T @ ray_cam
            d = d / d.norm()
            colour = torch.sigmoid(sh_basis(d.float()[None], 2) @ sky.coeffs)[0]
            errs += (colour - sample.inputs.images[v, y, x]).abs().tolist()
    expect = sum(errs) / len(errs)
    assert math.isclose(float(sky_rgb_term(sky, sample, 100.0)), expect, rel_tol=1e-4)
    assert float(sky_rgb_term(sky, sample, 1000.0)) == 0.0

    cfg = dataclasses.replace(tiny_config("pixel_baseline"), sky=SkyConfig())
    torch.manual_seed(0)
    model = FocusGS(cfg).train()
    recon = model(sample)
    plain = Objective(FocusGSLoss(NO_LPIPS)).terms(model, recon, sample)
    terms = Objective(FocusGSLoss(dataclasses.replace(NO_LPIPS, lambda_sky_rgb=2.0))).terms(model, recon, sample)
    assert "sky_alpha" not in terms
    torch.testing.assert_close(terms["total"], plain["total"] + 2.0 * terms["sky_rgb"])
    terms["sky_rgb"].backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.pixel.head.parameters())
    assert model.sky.mlp[-1].weight.grad.abs().sum() > 0


def test_comp_depth_target_is_the_pseudo_depth_the_base_was_placed_at(monkeypatch):
    """With model.pixel.depth_align the masked depth term's target is the scale-corrected pseudo depth the pixel
    branch read, not the sample's (the correction itself is tests/model/test_depth_align.py's; here it is a
    stand-in that scales each view by a known factor)."""
    import focusgs_warp.model.pixel_branch as pixel_branch

    factors = torch.tensor([1.1, 0.9, 1.0, 1.05, 0.95, 1.2])
    monkeypatch.setattr(pixel_branch, "align_depth_scales",
                        lambda depth, Ks, viewmats: (depth * factors[:, None, None], torch.log(factors)))
    torch.manual_seed(0)
    sample = tiny_sample()
    obj = Objective(FocusGSLoss(NO_LPIPS))
    seen = {}
    forward = obj.loss.forward
    monkeypatch.setattr(obj.loss, "forward", lambda *a, **k: seen.update(k) or forward(*a, **k))
    for align in (False, True):
        cfg = tiny_config("focusgs")
        cfg = dataclasses.replace(cfg, pixel=dataclasses.replace(cfg.pixel, depth_align=align))
        obj(FocusGS(cfg).train(), sample)
        expected = sample.pseudo_depth * (factors[:, None, None] if align else 1.0)
        torch.testing.assert_close(seen["comp_target_depth"], expected)
