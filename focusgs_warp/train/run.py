"""A whole training run's config (model + loss + trainer + data), loaded strictly from YAML.

Importing it loads no training loop (the trainer's options live in ``trainer_config``), so every
command can read a checkpoint's config (:mod:`focusgs_warp.restore`).

``configs/<scale>/<row>.yaml`` mirror :func:`focusgs_warp.model.presets.preset` (a test checks they
load to exactly the preset), so the YAML tree mirrors the source tree: ``model.backbone``,
``model.pixel``, ``model.completion.attention``, ``loss``, ``trainer``, ``data``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field

import yaml

from focusgs_warp.config import check_fields, from_dict, load_yaml, to_dict
from focusgs_warp.data.online import OnlineConfig
from focusgs_warp.data.registry import DataConfig
from focusgs_warp.model.focusgs import FocusGSConfig
from focusgs_warp.model.presets import preset, scaled_queries
from focusgs_warp.train.losses import LossConfig
from focusgs_warp.train.run_checks import check_run_config
from focusgs_warp.train.trainer_config import TrainerConfig


@dataclass(frozen=True)
class RunConfig:
    """Everything ``focusgs train`` needs; ``row`` names the table row it reproduces (informational)."""

    model: FocusGSConfig = field(default_factory=FocusGSConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    data: DataConfig = field(default_factory=DataConfig)
    row: str = "focusgs"

    def __post_init__(self) -> None:
        check_fields(self)
        check_run_config(self)


def load_run_config(path: str, overrides=()) -> RunConfig:
    return load_yaml(RunConfig, path, overrides)


def run_config_from_dict(data: dict) -> RunConfig:
    """The run config of a stored dict (e.g. a checkpoint's), written by this or an earlier version."""
    return from_dict(RunConfig, migrate_run_config(data))


def migrate_run_config(data: Mapping) -> dict:
    """A stored run-config dict in today's layout (a copy; today's dicts come back equal).

    Moved fields: ``model.ambiguity.learned_mask_weight`` -> ``loss.learned_mask_weight`` (the weight is
    the loss's, not the model's; checkpoints written before the query-source refactor have it in the model).
    """
    out = copy.deepcopy(dict(data))
    ambiguity = (out.get("model") or {}).get("ambiguity")
    if isinstance(ambiguity, dict) and "learned_mask_weight" in ambiguity:
        weight = ambiguity.pop("learned_mask_weight")
        loss = out.setdefault("loss", {})
        if isinstance(loss, dict):
            loss.setdefault("learned_mask_weight", weight)
    return out


def config_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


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
    if scale not in SCALES:
        raise ValueError(f"scale: expected one of {sorted(SCALES)}, got {scale!r}")
    (h, w), trainer, root = SCALES[scale]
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
