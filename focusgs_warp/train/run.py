"""A whole training run's config (model + loss + trainer + data), loaded strictly from YAML.

``configs/<scale>/<row>.yaml`` mirror :func:`focusgs_warp.model.presets.preset` (a test checks they
load to exactly the preset), so the YAML tree mirrors the source tree: ``model.backbone``,
``model.pixel``, ``model.completion.attention``, ``loss``, ``trainer``, ``data``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal

import torch

from focusgs_warp.config import ConfigError, from_dict, load_yaml, to_dict
from focusgs_warp.data.online import OnlineConfig
from focusgs_warp.model.focusgs import FocusGS, FocusGSConfig
from focusgs_warp.train.losses import LossConfig
from focusgs_warp.train.trainer import TrainerConfig


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from."""

    root: str = "data/synthetic"
    """Dataset root (``focusgs data build --out ROOT``, an Omni-Scene / RealEstate10K root, or for the online
    kind the folder of its USD streets, generated there when missing)."""
    kind: Literal["synthetic", "omniscene", "re10k", "online"] = "synthetic"
    """Which loader reads ``root``; "online" renders bins on the training device (``data.online``)."""
    train_split: str = "train"
    """Split used by ``focusgs train``."""
    eval_split: str = "test"
    """Split used by ``focusgs eval`` unless ``--split`` is given."""
    resolution: tuple[int, int] | None = None
    """Resize to (H, W) for the loaders that support it (Omni-Scene bins); None keeps the stored size. The
    online kind renders at this size (required there)."""
    online: OnlineConfig = field(default_factory=OnlineConfig)
    """Settings of the online kind (``focusgs_warp.data.online``)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything ``focusgs train`` needs; ``row`` names the table row it reproduces (informational)."""

    model: FocusGSConfig = field(default_factory=FocusGSConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    data: DataConfig = field(default_factory=DataConfig)
    row: str = "focusgs"

    def __post_init__(self) -> None:
        from focusgs_warp.train.run_checks import check_run_config

        check_run_config(self)


def load_run_config(path: str, overrides=()) -> RunConfig:
    return load_yaml(RunConfig, path, overrides)


def run_config_from_dict(data: dict) -> RunConfig:
    return from_dict(RunConfig, data)


def open_dataset(cfg: DataConfig, split: str):
    """The torch Dataset of ``split`` (items are :class:`focusgs_warp.data.sample.Sample`)."""
    if cfg.kind == "online":
        from focusgs_warp.data.online import open_online

        if cfg.resolution is None:
            raise ConfigError("data.resolution: the online data kind needs (H, W), e.g. [224, 400]")
        return open_online(cfg.online, split, scene_dir=cfg.root, resolution=tuple(cfg.resolution))
    if not os.path.isdir(cfg.root):
        raise ConfigError(f"data.root: dataset folder not found: {cfg.root!r} (build one with `focusgs data build`)")
    if cfg.kind == "synthetic":
        from focusgs_warp.data.dataset import BenchmarkDataset

        return BenchmarkDataset(cfg.root, split)
    if cfg.kind == "omniscene":
        from focusgs_warp.data.nuscenes import OmniSceneBins

        return OmniSceneBins(cfg.root, split=split, resolution=cfg.resolution)
    from focusgs_warp.data.re10k import Re10kDataset

    return Re10kDataset(cfg.root, stage=split)


def model_from_checkpoint(path: str, *, device="cpu") -> tuple[FocusGS, RunConfig, dict]:
    """Rebuild the model of a ``focusgs train`` checkpoint and load its weights."""
    from focusgs_warp.train.checkpoint import CheckpointError, read_checkpoint

    ckpt = read_checkpoint(path, map_location="cpu")
    if not ckpt.get("config"):
        raise CheckpointError(f"{path}: checkpoint has no run config (was it written by `focusgs train`?)")
    cfg = run_config_from_dict(ckpt["config"])
    model = FocusGS(cfg.model, restore=True)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg, ckpt


def config_yaml(cfg: RunConfig) -> str:
    import yaml

    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


SCALES = {
    # scale: (resolution, trainer overrides, data root)
    "paper": ((224, 400), dict(max_steps=100_000, batch_size=2, warmup_steps=1000, checkpoint_every=5000,
                               preview_every=1000), "data/synthetic_224x400"),
    "cpu": ((112, 200), dict(max_steps=2000, batch_size=1, warmup_steps=100, checkpoint_every=250,
                             preview_every=250), "data/synthetic_112x200"),
    "tiny": ((56, 100), dict(max_steps=600, batch_size=1, warmup_steps=50, lr=1e-3, checkpoint_every=100,
                             preview_every=100, log_every=10), "data/demo"),
    "gpu": ((112, 200), dict(max_steps=3000, batch_size=2, warmup_steps=200, lr=5e-4, checkpoint_every=500,
                             preview_every=500, log_every=25, precision="bf16"), "data/online_scenes"),
}
"""Per scale: training resolution, trainer settings and dataset root. The paper setting follows the
paper (AdamW 1e-4, backbone x0.1, 100k iterations, batch 4 = 2 per GPU on 2 GPUs); the CPU and tiny
settings train from scratch for minutes, so the tiny one uses lr 1e-3 (documented in the README). The gpu
setting trains one row inside one GPU call (``scripts/gpu_train.py``): streets rendered on the fly on the
GPU (data.kind=online), bf16, lr 5e-4 for a schedule of a few thousand steps, L1 only (no VGG weights on
that machine: LPIPS is switched off explicitly, not dropped)."""


def run_preset(row: str, scale: str) -> RunConfig:
    """The run config of ``configs/<scale>/<row>.yaml`` (``scripts/make_configs.py`` writes the files)."""
    from focusgs_warp.model.presets import preset

    if scale not in SCALES:
        raise ValueError(f"scale: expected one of {sorted(SCALES)}, got {scale!r}")
    (h, w), trainer, root = SCALES[scale]
    from focusgs_warp.model.presets import scaled_queries

    model = preset(row, scale=scale, n_queries=scaled_queries(60_000, h, w))
    # The paper's objective has LPIPS; at paper scale missing VGG weights are an error, not a dropped term.
    loss = LossConfig(lpips_required=scale == "paper")
    data = DataConfig(root=root, resolution=(h, w))
    if scale == "gpu":
        loss = LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)
        data = DataConfig(root=root, kind="online", resolution=(h, w),
                          online=OnlineConfig(train_scenes=32, test_scenes=4, test_bins_per_scene=4))
    return RunConfig(model=model, loss=loss, trainer=TrainerConfig(out_dir=f"runs/{scale}/{row}", **trainer),
                     data=data, row=row)
