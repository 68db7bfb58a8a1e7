"""A whole training run's config (model + loss + trainer + data), loaded strictly from YAML.

Importing it loads no training loop (the trainer's options live in ``trainer_config``), so every
command can read a checkpoint's config (:mod:`focusgs_warp.restore`).

The YAML tree mirrors the source tree: ``model.backbone``, ``model.pixel``, ``model.completion.attention``,
``loss``, ``trainer``, ``data``. The table rows at each scale are composed from small YAML files by
:mod:`focusgs_warp.presets`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field

import yaml

from focusgs_warp.config import check_fields, fill_defaults, from_dict, to_dict
from focusgs_warp.data.registry import DataConfig
from focusgs_warp.model.focusgs import FocusGSConfig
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


def run_config_from_dict(data: dict) -> RunConfig:
    """The run config of a stored dict (e.g. a checkpoint's), written by this or an earlier version."""
    return from_dict(RunConfig, migrate_run_config(data))


def migrate_run_config(data: Mapping) -> dict:
    """A stored run-config dict in today's layout (a copy; today's dicts come back equal).

    Moved fields: ``model.ambiguity.learned_mask_weight`` -> ``loss.learned_mask_weight`` (the weight is
    the loss's, not the model's; checkpoints written before the query-source refactor have it in the model).

    Added fields: an option added after the dict was written is filled in at its default, which by this
    project's rule is the behaviour from before the option existed (e.g. ``model.completion.pixel_level=false``),
    so such a checkpoint still resumes; a resume that sets the new option otherwise is refused as a change.
    """
    out = copy.deepcopy(dict(data))
    ambiguity = (out.get("model") or {}).get("ambiguity")
    if isinstance(ambiguity, dict) and "learned_mask_weight" in ambiguity:
        weight = ambiguity.pop("learned_mask_weight")
        loss = out.setdefault("loss", {})
        if isinstance(loss, dict):
            loss.setdefault("learned_mask_weight", weight)
    fill_defaults(RunConfig, out)
    return out


def config_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
