"""Tests of focusgs_warp.model.backbone: shapes, configs, and local checkpoint loading."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import torch
import torchvision
from torchvision.ops import FrozenBatchNorm2d

from focusgs_warp.model.backbone import (
    Backbone,
    BackboneConfig,
    build_resnet_trunk,
    extract_state_dict,
    load_dino_resnet50,
    load_resnet_weights,
)
from focusgs_warp.presets import preset

LIGHT = BackboneConfig(name="resnet18", fpn_channels=64, frozen_bn=False)
"""ResNet-18 + FPN 64 with trainable BN (the cpu scale's backbone), for tests that train from scratch."""


def _reference_state(name: str) -> dict[str, torch.Tensor]:
    """A randomly initialised torchvision ResNet's full state dict (with fc), as a checkpoint would hold."""
    torch.manual_seed(123)
    return getattr(torchvision.models, name)(weights=None).state_dict()


def test_cpu_scale_backbone_shapes(device):
    """The cpu scale's backbone returns 4 FPN levels of 64 channels at strides 4, 8, 16, 32, stride 4 first."""
    model = Backbone(preset("focusgs", scale="cpu").backbone).to(device)
    levels = model(torch.rand(2, 32, 48, 3, device=device))
    assert [tuple(t.shape) for t in levels] == [(2, 64, 8, 12), (2, 64, 4, 6), (2, 64, 2, 3), (2, 64, 1, 2)]
    assert model.strides == (4, 8, 16, 32) and model.out_channels == 64


def test_paper_backbone_resnet50_fpn128(tmp_path):
    """The paper scale's backbone is ResNet-50 with frozen BN and a 128-channel FPN (weights from a file the test
    writes)."""
    path = tmp_path / "resnet50.pth"
    torch.save(torchvision.models.resnet50(weights=None).state_dict(), path)
    model = Backbone(dataclasses.replace(preset("focusgs").backbone, weights_path=str(path)))
    assert model.initialisation == f"weights:{path}"
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert any(isinstance(m, FrozenBatchNorm2d) for m in model.modules())
    assert model.trunk.layer4[-1].conv3.out_channels == 2048
    with torch.no_grad():
        levels = model(torch.rand(1, 32, 64, 3))
    assert tuple(levels[0].shape) == (1, 128, 8, 16)


def test_paper_backbone_without_weights_is_refused():
    """The paper scale never trains from random weights by accident; random + frozen BN is refused too."""
    with pytest.raises(ValueError, match="weights_path"):
        Backbone(preset("focusgs").backbone)
    with pytest.raises(ValueError, match="frozen_bn"):
        Backbone(BackboneConfig(name="resnet18", fpn_channels=32, frozen_bn=True))
    explicit = BackboneConfig(name="resnet50", fpn_channels=128, frozen_bn=False, allow_random_init=True)
    model = Backbone(explicit)
    assert model.initialisation == "random"
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())


def test_gradients_reach_all_backbone_parameters():
    """Every trainable backbone parameter (trunk and FPN) gets a non-zero gradient."""
    model = Backbone(LIGHT)
    levels = model(torch.rand(2, 32, 32, 3))
    sum((lv * torch.randn_like(lv)).sum() for lv in levels).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize(
    "kwargs, field, exc",
    [
        ({"name": "vgg16"}, "name", ValueError),
        ({"fpn_channels": 0}, "fpn_channels", ValueError),
        ({"fpn_channels": 12.5}, "fpn_channels", ValueError),
        ({"frozen_bn": "yes"}, "frozen_bn", TypeError),
        ({"weights_path": 3}, "weights_path", TypeError),
    ],
)
def test_bad_config_names_field(kwargs, field, exc):
    """Invalid config values raise an error that names the field."""
    with pytest.raises(exc, match=field):
        BackboneConfig(**kwargs)


def test_channel_first_images_rejected():
    """Channel-first images are rejected with an error naming ``images``."""
    model = Backbone(LIGHT)
    with pytest.raises(ValueError, match="images"):
        model(torch.rand(1, 3, 32, 32))


def _wrap(state, layout):
    if layout == "plain":
        return dict(state)
    if layout == "state_dict":  # mmdet / mmcv
        return {"state_dict": {f"backbone.{k}": v for k, v in state.items()}, "meta": {"epoch": 3}}
    if layout == "model":  # DDP-wrapped
        return {"model": {f"module.{k}": v for k, v in state.items()}}
    if layout == "dino_full":  # DINO main_dino.py checkpoint: teacher and student with heads
        teacher = {f"backbone.{k}": v for k, v in state.items()}
        teacher["head.mlp.0.weight"] = torch.zeros(4, 4)
        student = {f"module.backbone.{k}": v + 1 for k, v in state.items()}
        return {"teacher": teacher, "student": student, "epoch": 100}
    if layout == "encoder":
        return {f"encoder.{k}": v for k, v in state.items()}
    raise AssertionError(layout)


@pytest.mark.parametrize("layout", ["plain", "state_dict", "model", "dino_full", "encoder"])
def test_load_checkpoint_layouts(tmp_path, layout):
    """Every common layout loads into the trunk with torchvision names; fc/heads are reported unexpected."""
    state = _reference_state("resnet18")
    path = tmp_path / "ckpt.pth"
    torch.save(_wrap(state, layout), path)
    trunk = build_resnet_trunk("resnet18", frozen_bn=False)
    report = load_resnet_weights(trunk, path)
    for key, value in trunk.state_dict().items():
        if not key.endswith("num_batches_tracked"):
            torch.testing.assert_close(value, state[key], rtol=0, atol=0, msg=key)
    assert report.missing == []
    assert "fc.weight" in report.unexpected and "fc.bias" in report.unexpected
    if layout == "dino_full":
        assert "head.mlp.0.weight" in report.unexpected  # teacher chosen, its head ignored


def test_load_dino_resnet50_into_frozen_bn(tmp_path):
    """A DINO-style ResNet-50 file (no fc, 'backbone.' prefix) loads into a frozen-BN trunk."""
    state = {k: v for k, v in _reference_state("resnet50").items() if not k.startswith("fc.")}
    path = tmp_path / "dino_resnet50_pretrain.pth"
    torch.save({f"backbone.{k}": v for k, v in state.items()}, path)
    trunk, report = load_dino_resnet50(path)
    assert isinstance(trunk.bn1, FrozenBatchNorm2d)
    torch.testing.assert_close(trunk.layer3[2].conv2.weight, state["layer3.2.conv2.weight"], rtol=0, atol=0)
    torch.testing.assert_close(trunk.bn1.running_var, state["bn1.running_var"], rtol=0, atol=0)
    assert report.missing == [] and report.unexpected == []


def test_backbone_config_loads_weights(tmp_path):
    """BackboneConfig.weights_path loads the file at construction and keeps the report."""
    state = _reference_state("resnet18")
    path = tmp_path / "r18.pth"
    torch.save({"state_dict": state}, path)
    model = Backbone(BackboneConfig(name="resnet18", fpn_channels=32, weights_path=str(path), frozen_bn=False))
    torch.testing.assert_close(model.trunk.conv1.weight, state["conv1.weight"], rtol=0, atol=0)
    assert model.weights_report is not None and "fc.weight" in model.weights_report.unexpected


def test_shape_mismatch_raises(tmp_path):
    """A checkpoint of another architecture raises, listing every mismatching key."""
    state = _reference_state("resnet18")
    state["conv1.weight"] = torch.zeros(64, 3, 5, 5)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"conv1\.weight: checkpoint \[64, 3, 5, 5\] vs model \[64, 3, 7, 7\]"):
        load_resnet_weights(build_resnet_trunk("resnet18", frozen_bn=False), path)
    torch.save(_reference_state("resnet18"), path)
    with pytest.raises(ValueError, match="shape mismatches"):  # resnet18 file into a resnet50 trunk
        load_dino_resnet50(path)


def test_missing_keys_strict_and_lenient(tmp_path):
    """Missing trunk weights raise when strict and warn (reported) when not."""
    state = _reference_state("resnet18")
    del state["layer4.1.conv2.weight"]
    path = tmp_path / "partial.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match="layer4.1.conv2.weight"):
        load_resnet_weights(build_resnet_trunk("resnet18", frozen_bn=False), path)
    with pytest.warns(UserWarning, match="left at init"):
        report = load_resnet_weights(build_resnet_trunk("resnet18", frozen_bn=False), path, strict=False)
    assert report.missing == ["layer4.1.conv2.weight"]


def test_unrelated_or_absent_files(tmp_path):
    """A file with no matching key, a missing file, and a non-tensor mapping give clear errors."""
    path = tmp_path / "other.pth"
    torch.save({"decoder.weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="no key"):
        load_resnet_weights(build_resnet_trunk("resnet18", frozen_bn=False), path)
    with pytest.raises(FileNotFoundError, match="weights_path"):
        load_resnet_weights(build_resnet_trunk("resnet18", frozen_bn=False), tmp_path / "none.pth")
    with pytest.raises(ValueError, match="no tensors"):
        extract_state_dict({"epoch": 3, "optimizer": {"lr": 0.1}})


def test_pickled_checkpoint_needs_allow_pickle(tmp_path):
    """A checkpoint holding non-tensor objects (DINO's args) needs allow_pickle=True."""
    state = _reference_state("resnet18")
    path = tmp_path / "with_args.pth"
    torch.save({"teacher": state, "args": argparse.Namespace(arch="resnet18")}, path)
    trunk = build_resnet_trunk("resnet18", frozen_bn=False)
    with pytest.raises(ValueError, match="allow_pickle"):
        load_resnet_weights(trunk, path)
    report = load_resnet_weights(trunk, path, allow_pickle=True)
    assert report.missing == []
