"""Image backbone: torchvision ResNet + FPN -> multi-scale feature maps, stride 4 first.

Omni-Scene (reference/protocols_and_baselines.md 1.1) uses a ResNet-50 initialised from DINO, frozen
BatchNorm, and an FPN to 128 channels with 4 levels (strides 4/8/16/32); only the stride-4 level feeds the
pixel branch. Weights are never downloaded: torchvision models are built with ``weights=None`` and an
optional local checkpoint is loaded with :func:`load_resnet_weights` (DINO / mmdet / torchvision layouts).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torchvision
from torchvision.ops import FeaturePyramidNetwork
from torchvision.ops import FrozenBatchNorm2d as _TorchvisionFrozenBN

from focusgs_warp.checks import check_positive_int, check_tensor
from focusgs_warp.config import check_fields


class FrozenBatchNorm2d(_TorchvisionFrozenBN):
    """torchvision's frozen BatchNorm (same buffers and state dict) as one ``addcmul`` in the input's dtype.

    torchvision's forward rebuilds ``scale`` and ``shift`` from the four buffers at every call (seven operators)
    and multiplies in float32, so under bf16 autocast every frozen BN of a ResNet promoted its conv's bf16 output
    to float32 (the ReLU and the residual add then ran in float32, and the next conv cast back). Here ``scale``
    and ``shift`` are computed once in float32 (float64 for float64 buffers), cast to the input's dtype, and
    kept until a buffer changes (in place, as ``load_state_dict`` does, or replaced, as ``.to()`` does; the key
    is each buffer's storage and version counter), so a call is one operator that keeps the activation's dtype.
    In float32 the result is torchvision's up to rounding (one fused multiply-add instead of a multiply and an
    add).
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__(num_features, eps)
        self._affine_cache: tuple | None = None

    def _affine(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        buffers = (self.weight, self.bias, self.running_mean, self.running_var)
        key = (tuple((b.data_ptr(), b._version) for b in buffers), self.weight.device, dtype,
               torch.is_inference_mode_enabled())
        if self._affine_cache is None or self._affine_cache[0] != key:
            with torch.no_grad(), torch.autocast(device_type=self.weight.device.type, enabled=False):
                wide = torch.promote_types(self.weight.dtype, torch.float32)  # float32, or float64 buffers
                scale = self.weight.to(wide) * (self.running_var.to(wide) + self.eps).rsqrt()
                shift = self.bias.to(wide) - self.running_mean.to(wide) * scale
            self._affine_cache = (key, scale.to(dtype).reshape(1, -1, 1, 1), shift.to(dtype).reshape(1, -1, 1, 1))
        return self._affine_cache[1], self._affine_cache[2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale, shift = self._affine(x.dtype)
        return torch.addcmul(shift, x, scale)


class TinyTrunk(nn.Module):
    """A ResNet-shaped 4-stage CNN (16/32/64/128 channels, strides 4-32, ~0.3 M parameters) for the
    demo checkpoint and CPU tests: same attribute names as a torchvision ResNet, so the FPN wiring and
    weight loading treat it alike. Not a pretrained architecture."""

    def __init__(self, *, weights=None, norm_layer=nn.BatchNorm2d) -> None:
        super().__init__()
        if weights is not None:
            raise ValueError("weights: the tiny trunk has no published weights")
        self.conv1 = nn.Conv2d(3, 16, 3, stride=2, padding=1, bias=False)
        self.bn1 = norm_layer(16)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)

        def stage(c_in, c_out, stride):
            return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False), norm_layer(c_out),
                                 nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                                 norm_layer(c_out), nn.ReLU(inplace=True))

        self.layer1 = stage(16, 16, 1)
        self.layer2 = stage(16, 32, 2)
        self.layer3 = stage(32, 64, 2)
        self.layer4 = stage(64, 128, 2)
        self.fc = nn.Identity()
        self.avgpool = nn.Identity()


RESNETS = {
    "tiny": (TinyTrunk, (16, 32, 64, 128)),
    "resnet18": (torchvision.models.resnet18, (64, 128, 256, 512)),
    "resnet34": (torchvision.models.resnet34, (64, 128, 256, 512)),
    "resnet50": (torchvision.models.resnet50, (256, 512, 1024, 2048)),
    "resnet101": (torchvision.models.resnet101, (256, 512, 1024, 2048)),
}
"""Supported trunks: name -> (torchvision constructor, channels of layer1..layer4)."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Wrappers that training frameworks put around a ResNet's keys (DDP "module.", DINO "backbone.",
# mmdet "backbone.", torchvision detection "body.", encoders "encoder.", Lightning "model.").
_PREFIXES = ("module.", "backbone.", "encoder.", "body.", "model.")
# Keys under which checkpoints nest the state dict, tried in this order (DINO's full checkpoints keep
# "teacher" and "student"; the teacher is the one DINO evaluates).
_CONTAINERS = ("state_dict", "model", "teacher", "student", "module")


@dataclass(frozen=True)
class BackboneConfig:
    """Configuration of :class:`Backbone` (validated on construction)."""

    name: str = "resnet50"
    """Trunk: a key of :data:`RESNETS`, "tiny" (:class:`TinyTrunk`) or "resnet18/34/50/101" (torchvision)."""
    fpn_channels: int = 128
    """Channels of every FPN output level (Omni-Scene: 128)."""
    weights_path: str | None = None
    """Local ResNet checkpoint (e.g. DINO ResNet-50) loaded at construction; None trains from scratch."""
    frozen_bn: bool = True
    """Use FrozenBatchNorm2d (fixed statistics and affine, like mmdet ``requires_grad=False, norm_eval``).
    Meant for pretrained weights: from scratch, frozen default BN is the identity, so the smaller scales
    use trainable BatchNorm instead."""
    allow_random_init: bool = True
    """Whether a trunk without ``weights_path`` may start from random weights. The paper scale sets False:
    FocusGS/Omni-Scene use DINO ResNet-50 weights, and training the paper setting from scratch would be a
    different model, so a missing file is then an error instead of a silent change."""
    strict_weights: bool = True
    """Raise when the checkpoint lacks any trunk weight; False loads what matches and warns."""
    normalize_input: bool = True
    """Apply ImageNet mean/std normalisation inside ``forward`` (inputs are RGB in [0, 1])."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.name not in RESNETS:
            raise ValueError(f"name: expected one of {sorted(RESNETS)}, got {self.name!r}")
        check_positive_int("fpn_channels", self.fpn_channels)


@dataclass
class WeightsReport:
    """What :func:`load_resnet_weights` did.

    Attributes:
        loaded: trunk keys taken from the checkpoint.
        missing: trunk keys the checkpoint lacks (left at their initial values).
        unexpected: checkpoint keys (after prefix stripping) that are not trunk keys (e.g. ``fc.*``,
            DINO projection heads); ignored.
    """

    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)


def extract_state_dict(checkpoint: Mapping) -> dict[str, torch.Tensor]:
    """The flat tensor dict of a checkpoint: unwraps nested containers and strips wrapper prefixes.

    Accepts a plain state dict, ``{"state_dict": ...}``, ``{"model": ...}``, DINO's
    ``{"teacher": ..., "student": ...}``, and keys prefixed by ``module.``, ``backbone.``, ``encoder.``,
    ``body.`` or ``model.`` (in any nesting, e.g. ``module.backbone.conv1.weight``).
    """
    if not isinstance(checkpoint, Mapping):
        raise TypeError(f"checkpoint: expected a mapping, got {type(checkpoint).__name__}")
    state = checkpoint
    while not any(isinstance(v, torch.Tensor) for v in state.values()):
        inner = next((state[k] for k in _CONTAINERS if isinstance(state.get(k), Mapping)), None)
        if inner is None:
            raise ValueError(
                f"checkpoint: no tensors found; top-level keys {sorted(state)[:10]} hold none of {_CONTAINERS}"
            )
        state = inner
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            continue
        stripped = True
        while stripped:
            stripped = False
            for prefix in _PREFIXES:
                if key.startswith(prefix):
                    key, stripped = key[len(prefix):], True
        out[key] = value
    return out


def load_resnet_weights(
    trunk: nn.Module, path: str | os.PathLike, *, strict: bool = True, allow_pickle: bool = False
) -> WeightsReport:
    """Load a local ResNet checkpoint into ``trunk`` (torchvision key names, no ``fc``).

    Args:
        trunk: a torchvision ResNet (``fc``/``avgpool`` may be removed).
        path: checkpoint file (``torch.save`` output) in any layout :func:`extract_state_dict` accepts.
        strict: raise when a trunk weight is missing from the checkpoint.
        allow_pickle: load with ``weights_only=False`` (only for trusted files holding non-tensor objects,
            such as DINO's full training checkpoints with an ``args`` namespace).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: shape mismatches (every mismatching key listed), no matching key at all, or missing
            keys when ``strict``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weights_path: no file at {path!r}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except Exception as err:  # noqa: BLE001 - re-raised with the file name and the remedy
        raise ValueError(
            f"weights_path: could not read {path!r} as a tensor checkpoint ({err}); if the file is trusted "
            "and holds non-tensor objects, load it with allow_pickle=True"
        ) from err
    source = extract_state_dict(checkpoint)
    target = trunk.state_dict()
    report = WeightsReport()
    mismatches, to_load = [], {}
    for key, value in source.items():
        if key.endswith("num_batches_tracked"):
            continue  # a BN step counter, not a weight; FrozenBatchNorm2d has none
        if key not in target:
            report.unexpected.append(key)
        elif tuple(value.shape) != tuple(target[key].shape):
            mismatches.append(f"{key}: checkpoint {list(value.shape)} vs model {list(target[key].shape)}")
        else:
            to_load[key] = value
    if mismatches:
        raise ValueError(f"weights_path: {len(mismatches)} shape mismatches in {path!r}: " + "; ".join(mismatches))
    if not to_load:
        raise ValueError(f"weights_path: no key of {path!r} matches the ResNet trunk (first keys: {list(source)[:5]})")
    report.missing = [k for k in target if k not in to_load and not k.endswith("num_batches_tracked")]
    report.loaded = sorted(to_load)
    if report.missing and strict:
        raise ValueError(f"weights_path: {len(report.missing)} trunk weights missing from {path!r}: {report.missing[:8]}")
    trunk.load_state_dict(to_load, strict=False)
    if report.missing:
        warnings.warn(f"weights_path: {len(report.missing)} trunk weights left at init: {report.missing[:8]}")
    return report


def build_resnet_trunk(name: str, *, frozen_bn: bool) -> nn.Module:
    """A torchvision ResNet without ``avgpool``/``fc``, randomly initialised (never downloads)."""
    if name not in RESNETS:
        raise ValueError(f"name: expected one of {sorted(RESNETS)}, got {name!r}")
    ctor, _ = RESNETS[name]
    norm = FrozenBatchNorm2d if frozen_bn else nn.BatchNorm2d
    trunk = ctor(weights=None, norm_layer=norm)
    del trunk.fc, trunk.avgpool
    return trunk


def load_dino_resnet50(
    path: str | os.PathLike, *, frozen_bn: bool = True, strict: bool = True, allow_pickle: bool = False
) -> tuple[nn.Module, WeightsReport]:
    """A ResNet-50 trunk with DINO (or any ResNet-50) weights from a local file, and the load report."""
    trunk = build_resnet_trunk("resnet50", frozen_bn=frozen_bn)
    report = load_resnet_weights(trunk, path, strict=strict, allow_pickle=allow_pickle)
    return trunk, report


def check_initialisation(config: BackboneConfig) -> None:
    """Refuse the two silent ways a backbone can differ from what its config means (module docstring)."""
    if config.weights_path is not None:
        return
    if not config.allow_random_init:
        raise ValueError(
            "weights_path: this backbone needs pretrained weights (the paper preset: DINO ResNet-50 from a local "
            "file) and none were given; set model.backbone.weights_path=PATH, or model.backbone.allow_random_init="
            "true and model.backbone.frozen_bn=false to train from random weights on purpose")
    if config.frozen_bn:
        raise ValueError(
            "frozen_bn: frozen BatchNorm on random weights is the identity (mean 0, var 1, weight 1, bias 0); set "
            "model.backbone.frozen_bn=false (trainable BatchNorm) or give model.backbone.weights_path")


class Backbone(nn.Module):
    """ResNet + FPN: images [V, H, W, 3] in [0, 1] -> FPN levels, stride 4 first.

    ``forward`` returns a list of 4 tensors ``[V, fpn_channels, ceil(H/s), ceil(W/s)]`` for s = 4, 8, 16, 32.
    """

    def __init__(self, config: BackboneConfig, *, restore: bool = False) -> None:
        """``restore=True``: the weights will come from a model checkpoint, so ``weights_path`` is not read and
        the initialisation checks are skipped."""
        super().__init__()
        if not isinstance(config, BackboneConfig):
            raise TypeError(f"config: expected a BackboneConfig, got {type(config).__name__}")
        self.config = config
        if not restore:
            check_initialisation(config)
        self.trunk = build_resnet_trunk(config.name, frozen_bn=config.frozen_bn)
        self.weights_report: WeightsReport | None = None
        if config.weights_path is not None and not restore:
            self.weights_report = load_resnet_weights(self.trunk, config.weights_path, strict=config.strict_weights)

        self.fpn = FeaturePyramidNetwork(list(RESNETS[config.name][1]), config.fpn_channels)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def initialisation(self) -> str:
        """What the trunk started from: ``"random"`` or ``"weights:<path>"`` (recorded in checkpoints)."""
        return "random" if self.config.weights_path is None else f"weights:{os.fspath(self.config.weights_path)}"

    @property
    def out_channels(self) -> int:
        return self.config.fpn_channels

    @property
    def strides(self) -> tuple[int, ...]:
        return (4, 8, 16, 32)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Args: images [V, H, W, 3] RGB in [0, 1] (channel-last, like ``Views.images``)."""
        check_tensor("images", images, ("V", "H", "W", 3), dtype=(torch.float32, torch.float16, torch.bfloat16))
        x = images.permute(0, 3, 1, 2)
        if self.config.normalize_input:
            x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        t = self.trunk
        x = t.maxpool(t.relu(t.bn1(t.conv1(x))))
        c2 = t.layer1(x)
        c3 = t.layer2(c2)
        c4 = t.layer3(c3)
        c5 = t.layer4(c4)
        levels = self.fpn({"c2": c2, "c3": c3, "c4": c4, "c5": c5})
        return list(levels.values())
