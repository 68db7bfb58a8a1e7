"""Tests of focusgs_warp.train.losses: term values against hand computations, wiring, configs."""

from __future__ import annotations

import sys

import pytest
import torch

from focusgs_warp.eval import metrics
from focusgs_warp.train.losses import FocusGSLoss, LossConfig, l1_loss, masked_depth_l1, masked_l1, masked_lpips

V, H, W = 3, 12, 16
NO_LPIPS = LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)


class FakeLpips(torch.nn.Module):
    """Stand-in for LpipsMetric: per-pixel squared error summed over channels (map) or its image mean."""

    available = True

    def forward(self, pred, target, *, spatial=False):
        m = (pred - target).square().sum(dim=-1)
        return m if spatial else m.flatten(1).mean(dim=1)


def _batch(device="cpu", h=H, w=W):
    gen = torch.Generator().manual_seed(11)
    r = lambda *s: torch.rand(*s, generator=gen).to(device)  # noqa: E731
    mask = r(V, h, w) > 0.7
    return dict(rgb=r(V, h, w, 3), target_rgb=r(V, h, w, 3), comp_rgb=r(V, h, w, 3), comp_target_rgb=r(V, h, w, 3),
                comp_depth=10 * r(V, h, w), comp_target_depth=10 * r(V, h, w), ambiguity_mask=mask)


def test_masked_terms_match_hand_computation(device):
    """Masked L1 / depth L1 are means over masked pixels only (depth optionally weighted)."""
    b = _batch(device)
    m = b["ambiguity_mask"]
    err = (b["comp_rgb"] - b["comp_target_rgb"]).abs()[m]
    torch.testing.assert_close(masked_l1(b["comp_rgb"], b["comp_target_rgb"], m), err.mean())
    derr = (b["comp_depth"] - b["comp_target_depth"]).abs()
    torch.testing.assert_close(masked_depth_l1(b["comp_depth"], b["comp_target_depth"], m), derr[m].mean())
    w = torch.rand(V, H, W, device=device)
    torch.testing.assert_close(masked_depth_l1(b["comp_depth"], b["comp_target_depth"], m, weights=w),
                               (derr * w)[m].sum() / m.sum())
    torch.testing.assert_close(masked_l1(b["comp_rgb"], b["comp_target_rgb"], m.float()), err.mean())
    torch.testing.assert_close(l1_loss(b["rgb"], b["target_rgb"]), (b["rgb"] - b["target_rgb"]).abs().mean())


def test_float_mask_uses_only_value_one():
    """A float mask counts only pixels equal to 1 (the paper's rule), not partial values."""
    pred, target = torch.ones(1, 2, 2, 3), torch.zeros(1, 2, 2, 3)
    pred[0, 0, 1] = 5.0
    mask = torch.tensor([[[1.0, 0.5], [0.0, 0.0]]])
    assert float(masked_l1(pred, target, mask)) == 1.0


def test_empty_mask_gives_zero_with_gradients():
    """An empty ambiguity mask gives 0 for every masked term and a finite (zero) gradient."""
    b = _batch()
    b["ambiguity_mask"] = torch.zeros(V, H, W, dtype=torch.bool)
    b["comp_rgb"].requires_grad_(True)
    terms = FocusGSLoss(NO_LPIPS)(**b)
    assert float(terms["comp_l1"].detach()) == 0.0 and float(terms["comp_depth"].detach()) == 0.0
    terms["total"].backward()
    assert float(b["comp_rgb"].grad.abs().sum()) == 0.0


def test_total_is_weighted_sum(device):
    """total = L1 + l1*LPIPS + l2*(L1_c + lc1*LPIPS_c + lc2*D_c), with a stand-in LPIPS."""
    cfg = LossConfig(lambda_lpips=0.3, lambda_comp=0.7, lambda_comp_lpips=0.2, lambda_comp_depth=0.05)
    loss = FocusGSLoss(NO_LPIPS)
    loss.config, loss.lpips = cfg, FakeLpips()
    b = _batch(device)
    t = loss(**b)
    assert set(t) == {"full_l1", "full_lpips", "comp_l1", "comp_lpips", "comp_depth", "comp", "total"}
    comp = t["comp_l1"] + 0.2 * t["comp_lpips"] + 0.05 * t["comp_depth"]
    torch.testing.assert_close(t["comp"], comp)
    torch.testing.assert_close(t["total"], t["full_l1"] + 0.3 * t["full_lpips"] + 0.7 * comp)
    torch.testing.assert_close(t["full_lpips"], FakeLpips()(b["rgb"], b["target_rgb"]).mean())


def test_masked_lpips_modes():
    """masked_image compares the masked images; spatial averages the LPIPS map over masked pixels."""
    b = _batch()
    fake, m = FakeLpips(), b["ambiguity_mask"]
    p, t = b["comp_rgb"], b["comp_target_rgb"]
    mi = masked_lpips(fake, p, t, m, mode="masked_image")
    torch.testing.assert_close(mi, fake(p * m[..., None], t * m[..., None]).mean())
    sp = masked_lpips(fake, p, t, m, mode="spatial")
    torch.testing.assert_close(sp, fake(p, t, spatial=True)[m].mean())
    with pytest.raises(ValueError, match="mode"):
        masked_lpips(fake, p, t, m, mode="box")


def test_rows_without_completion():
    """Without completion inputs only the full terms exist; gradients reach the render."""
    b = _batch()
    b["rgb"].requires_grad_(True)
    t = FocusGSLoss(NO_LPIPS)(b["rgb"], b["target_rgb"])
    assert set(t) == {"full_l1", "total"}
    t["total"].backward()
    assert b["rgb"].grad is not None


def test_partial_completion_inputs_named():
    """Passing some but not all completion inputs names the first missing one."""
    b = _batch()
    del b["comp_target_depth"]
    with pytest.raises(ValueError, match="comp_target_depth"):
        FocusGSLoss(NO_LPIPS)(**b)


def test_shape_errors_named():
    """A mask or depth of the wrong size raises an error naming it."""
    b = _batch()
    with pytest.raises(ValueError, match="ambiguity_mask"):
        FocusGSLoss(NO_LPIPS)(**{**b, "ambiguity_mask": torch.ones(V, H, W + 1, dtype=torch.bool)})
    with pytest.raises(ValueError, match="comp_depth"):
        FocusGSLoss(NO_LPIPS)(**{**b, "comp_depth": torch.ones(V, H + 1, W)})


def test_lpips_unavailable_is_dropped_or_required(monkeypatch):
    """Default weights without lpips: one warning and no LPIPS keys; lpips_required=True raises."""
    monkeypatch.setitem(sys.modules, "lpips", None)
    monkeypatch.setattr(metrics, "_WARNED", set())
    with pytest.warns(UserWarning, match="LPIPS unavailable"):
        loss = FocusGSLoss(LossConfig())
    assert not loss.lpips_available
    assert set(loss(**_batch())) == {"full_l1", "comp_l1", "comp_depth", "comp", "total"}
    with pytest.raises(RuntimeError, match="LPIPS required"):
        FocusGSLoss(LossConfig(lpips_required=True))


def test_real_lpips_spatial_if_installed(tmp_path):
    """With lpips and a local (random) VGG16 file, both masked LPIPS modes run and give gradients."""
    pytest.importorskip("lpips")
    import torchvision

    path = tmp_path / "vgg16.pth"
    torch.save(torchvision.models.vgg.make_layers(torchvision.models.vgg.cfgs["D"]).state_dict(), path)
    b = _batch(h=32, w=32)
    b["comp_rgb"].requires_grad_(True)
    for mode in ("masked_image", "spatial"):
        loss = FocusGSLoss(LossConfig(vgg_weights=str(path), lpips_required=True, masked_lpips=mode))
        terms = loss(**b)
        assert float(terms["comp_lpips"].detach()) > 0
        terms["total"].backward()
    assert float(b["comp_rgb"].grad.abs().sum()) > 0


def test_zero_lpips_weights_never_build_lpips(monkeypatch):
    """With both LPIPS weights 0 the metric is not built (no warning, even if required)."""
    monkeypatch.setitem(sys.modules, "lpips", None)
    monkeypatch.setattr(metrics, "_WARNED", set())
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss = FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0, lpips_required=True))
    assert loss.lpips is None


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"lambda_lpips": -0.1}, "lambda_lpips"),
        ({"lambda_comp": float("inf")}, "lambda_comp"),
        ({"lambda_comp_depth": "0.01"}, "lambda_comp_depth"),
        ({"masked_lpips": "box"}, "masked_lpips"),
        ({"lpips_required": 1}, "lpips_required"),
    ],
)
def test_bad_config_names_field(kwargs, field):
    """Invalid loss config values raise an error naming the field."""
    with pytest.raises((ValueError, TypeError), match=field):
        LossConfig(**kwargs)
