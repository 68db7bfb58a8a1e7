"""focusgs_warp.precision: names, the per-device "auto" default of eval and demo."""

import pytest
import torch

from focusgs_warp.precision import AUTO, Precision, check_precision, resolve_precision


def test_auto_is_bf16_on_cuda_and_fp32_elsewhere():
    assert resolve_precision(AUTO, "cpu") is Precision.FP32
    assert resolve_precision(AUTO, torch.device("cuda")) is Precision.BF16
    assert resolve_precision(AUTO, "cuda:1") is Precision.BF16
    for p in Precision:  # a named precision is kept on every device
        assert resolve_precision(p.value, "cpu") is p and resolve_precision(p, "cuda") is p


def test_bad_precisions_name_the_argument():
    with pytest.raises(ValueError, match=r"--precision: expected 'auto' or one of \['fp32', 'bf16'\], got 'fp16'"):
        resolve_precision("fp16", "cpu", name="--precision")
    with pytest.raises(ValueError, match=r"precision: expected one of \['fp32', 'bf16'\], got 'auto'"):
        check_precision(AUTO)  # "auto" is a command-line value, resolved before use
