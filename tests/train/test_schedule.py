"""Tests of focusgs_warp.train.schedule: parameter groups and warm-up + cosine values at key steps."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn

from focusgs_warp.train.schedule import WarmupCosine, param_groups


class Net(nn.Module):
    """A backbone (conv + batch norm) and a head (linear + layer norm + a frozen linear)."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
        self.head = nn.Linear(4, 2)
        self.norm = nn.LayerNorm(2)
        self.frozen = nn.Linear(2, 2)
        self.frozen.requires_grad_(False)


def _names(model: nn.Module, group: dict) -> set[str]:
    ids = {id(p) for p in group["params"]}
    return {n for n, p in model.named_parameters() if id(p) in ids}


def test_param_groups_split_backbone_and_decay():
    """Backbone at lr*mult, 1-D params without decay, frozen params left out."""
    model = Net()
    groups = param_groups(model, lr=1e-3, weight_decay=0.05)
    by_name = {g["name"]: g for g in groups}
    assert list(by_name) == ["backbone", "backbone_no_decay", "rest", "rest_no_decay"]
    assert _names(model, by_name["backbone"]) == {"backbone.0.weight"}
    assert _names(model, by_name["backbone_no_decay"]) == {"backbone.0.bias", "backbone.1.weight", "backbone.1.bias"}
    assert _names(model, by_name["rest"]) == {"head.weight"}
    assert _names(model, by_name["rest_no_decay"]) == {"head.bias", "norm.weight", "norm.bias"}
    assert [g["lr"] for g in groups] == pytest.approx([1e-4, 1e-4, 1e-3, 1e-3])
    assert [g["weight_decay"] for g in groups] == [0.05, 0.0, 0.05, 0.0]
    torch.optim.AdamW(groups)  # accepted as given


def test_param_groups_custom_prefixes_and_empty_groups_dropped():
    """Custom prefixes select the backbone; groups without parameters are omitted."""
    model = nn.Sequential(nn.Linear(2, 2, bias=False), nn.Linear(2, 2, bias=False))
    groups = param_groups(model, lr=1.0, weight_decay=0.1, backbone_prefixes=("0.",), backbone_lr_mult=0.5)
    assert [(g["name"], g["lr"]) for g in groups] == [("backbone", 0.5), ("rest", 1.0)]


def test_param_groups_bad_input():
    """Bad arguments name themselves."""
    with pytest.raises(TypeError, match="model"):
        param_groups("net", lr=1.0, weight_decay=0.0)
    with pytest.raises(ValueError, match="lr"):
        param_groups(Net(), lr=0.0, weight_decay=0.0)
    with pytest.raises(ValueError, match="weight_decay"):
        param_groups(Net(), lr=1.0, weight_decay=-1.0)
    with pytest.raises(TypeError, match="backbone_prefixes"):
        param_groups(Net(), lr=1.0, weight_decay=0.0, backbone_prefixes="backbone.")
    frozen = nn.Linear(2, 2).requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable"):
        param_groups(frozen, lr=1.0, weight_decay=0.0)


def test_warmup_cosine_key_steps():
    """Warm-up (s+1)/W, 1 at the end of warm-up, cosine midpoint, min ratio at and after total."""
    sched = WarmupCosine(warmup_steps=4, total_steps=12, min_lr_ratio=0.1)
    assert sched(0) == pytest.approx(0.25)
    assert sched(1) == pytest.approx(0.5)
    assert sched(3) == pytest.approx(1.0)
    assert sched(4) == pytest.approx(1.0)
    assert sched(8) == pytest.approx(0.55)  # half-way: 0.1 + 0.9 * 0.5
    assert sched(6) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4)))
    assert sched(12) == pytest.approx(0.1)
    assert sched(40) == pytest.approx(0.1)
    no_warmup = WarmupCosine(warmup_steps=0, total_steps=10, min_lr_ratio=0.0)
    assert no_warmup(0) == pytest.approx(1.0)
    assert no_warmup(10) == pytest.approx(0.0)


def test_warmup_cosine_drives_group_lrs():
    """The LambdaLR scales every group's own lr (backbone stays at 0.1x) step by step."""
    model = Net()
    opt = torch.optim.AdamW(param_groups(model, lr=1e-2, weight_decay=0.0))
    factor = WarmupCosine(warmup_steps=2, total_steps=6, min_lr_ratio=0.2)
    sched = factor.build(opt)
    for step in range(8):
        lrs = [g["lr"] for g in opt.param_groups]
        assert lrs == pytest.approx([1e-3 * factor(step)] * 2 + [1e-2 * factor(step)] * 2)
        opt.step()
        sched.step()
    assert sched.state_dict()["lr_lambdas"] == [None] * 4  # the schedule is not frozen into checkpoints


def test_warmup_cosine_bad_input():
    """Invalid schedules are rejected with the field name."""
    with pytest.raises(ValueError, match="warmup_steps"):
        WarmupCosine(warmup_steps=11, total_steps=10)
    with pytest.raises(ValueError, match="total_steps"):
        WarmupCosine(warmup_steps=0, total_steps=0)
    with pytest.raises(ValueError, match="min_lr_ratio"):
        WarmupCosine(warmup_steps=0, total_steps=5, min_lr_ratio=1.5)
    with pytest.raises(ValueError, match="step"):
        WarmupCosine(warmup_steps=0, total_steps=5)(-1)
