"""Tests for focusgs_warp.train.objective (render + FocusGS loss) and a tiny overfit run."""

import dataclasses

import torch

from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.model.presets import preset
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
