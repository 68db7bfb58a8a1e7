"""bf16_agreement: per-view PSNR of bf16 against fp32, with the anchors shared and drawn anew."""

import pytest
import torch

from focusgs_warp.eval.metrics import psnr
from focusgs_warp.eval.precision_check import bf16_agreement
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.precision import autocast

from tiny_model import tiny_config, tiny_sample


def test_same_anchors_is_the_bf16_render_on_the_fp32_queries():
    torch.manual_seed(0)
    model = FocusGS(tiny_config("focusgs")).eval()
    sample = tiny_sample()
    out = bf16_agreement(model, sample)
    assert set(out) == {"same_anchors", "own_draw", "fp32_other_draw"}
    assert all(len(v) == 6 for v in out.values())
    with torch.no_grad():  # an independent recomputation of the shared-anchor row
        ref = model(sample)
        gold = ref.render(sample.targets).rgb.clamp(0, 1)
        with autocast("cpu", "bf16"):
            bf = model(sample, anchors=ref.query_anchors()).render(sample.targets).rgb.float().clamp(0, 1)
    torch.testing.assert_close(torch.tensor(out["same_anchors"]), psnr(bf, gold), rtol=0, atol=1e-4)
    assert min(out["same_anchors"]) > 35.0  # bf16 rounding only (an untrained model: ~39-41 dB) ...
    assert max(out["fp32_other_draw"]) < min(out["same_anchors"])  # ... above what another fp32 draw moves


def test_without_completion_only_the_own_draw_and_eval_mode_required():
    torch.manual_seed(0)
    model = FocusGS(tiny_config("pixel_baseline"))
    with pytest.raises(ValueError, match="model: expected eval mode"):
        bf16_agreement(model, tiny_sample())
    out = bf16_agreement(model.eval(), tiny_sample())
    assert list(out) == ["own_draw"] and len(out["own_draw"]) == 6 and min(out["own_draw"]) > 30.0
