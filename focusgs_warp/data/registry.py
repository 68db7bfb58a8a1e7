"""One registry of the dataset kinds: ``data.kind`` -> an opener ``(DataConfig, split) -> Dataset``.

Every kind opens the same way, ``open_dataset(cfg, split)``, and every dataset class takes
``(root_or_scenes, split, *, options)``; items are :class:`focusgs_warp.data.sample.Sample`.
To add a kind: write its Dataset in ``data/<kind>.py``, add a member to :class:`DataKind` and one
``@register("<kind>")`` opener below (tests/data/test_registry.py checks that the two agree).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum

from torch.utils.data import Dataset

from focusgs_warp.config import ConfigError, check_fields
from focusgs_warp.data.build import SPLITS
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.omniscene import OmniSceneBins
from focusgs_warp.data.online import OnlineConfig, open_online
from focusgs_warp.data.re10k import Re10kDataset


class DataKind(str, Enum):
    """The dataset kinds (``data.kind``), one opener each in :data:`DATASETS`."""

    SYNTHETIC = "synthetic"  # a `focusgs data build` folder
    OMNISCENE = "omniscene"  # Omni-Scene bins
    RE10K = "re10k"  # RealEstate10K with an evaluation index
    ONLINE = "online"  # streets rendered on the training device (data.online)


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from."""

    root: str = "data/synthetic"
    """Dataset root (``focusgs data build --out ROOT``, an Omni-Scene / RealEstate10K root, or for the online
    kind the folder of its USD streets, generated there when missing)."""
    kind: DataKind = DataKind.SYNTHETIC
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

    def __post_init__(self) -> None:
        check_fields(self)


Opener = Callable[[DataConfig, str], Dataset]
DATASETS: dict[DataKind, Opener] = {}
"""``data.kind`` -> opener ``(cfg, split) -> Dataset``."""

RE10K_EVALUATION_INDEX = "evaluation_index.json"
"""The re10k kind reads its samples' context/target frames from ``root/<this file>``."""


def register(kind: str) -> Callable[[Opener], Opener]:
    """Decorator: ``@register("kind")`` makes ``open_dataset`` open ``data.kind: kind`` with the function."""
    def add(opener: Opener) -> Opener:
        try:
            DATASETS[DataKind(kind)] = opener
        except ValueError:
            raise ValueError(f"kind: {kind!r} is not a DataKind {[k.value for k in DataKind]}") from None
        return opener

    return add


def open_dataset(cfg: DataConfig, split: str) -> Dataset:
    """The torch Dataset of ``split`` of ``cfg.kind`` (items are :class:`focusgs_warp.data.sample.Sample`)."""
    return DATASETS[cfg.kind](cfg, split)


def at_root(cfg: DataConfig, root: str) -> DataConfig:
    """``cfg`` reading ``root`` instead: the ``--data`` of ``focusgs eval``, ``render`` and ``view``.

    A run on the online kind names the folder of its USD streets, where missing test streets are generated. Given
    a ``focusgs data build`` folder instead (a ``<split>/manifest.json`` inside, as ``focusgs demo`` writes), the
    samples are read from it (kind synthetic); before, the online kind generated its own test streets there and
    scored those, not the samples asked for.
    """
    kind = cfg.kind
    if kind is DataKind.ONLINE and any(os.path.isfile(os.path.join(root, s, "manifest.json")) for s in SPLITS):
        kind = DataKind.SYNTHETIC
    return replace(cfg, root=root, kind=kind)


def _existing_root(cfg: DataConfig) -> str:
    if not os.path.isdir(cfg.root):
        raise ConfigError(f"data.root: dataset folder not found: {cfg.root!r} (build one with `focusgs data build`)")
    return cfg.root


@register("synthetic")
def _open_synthetic(cfg: DataConfig, split: str) -> Dataset:
    return BenchmarkDataset(_existing_root(cfg), split)


@register("omniscene")
def _open_omniscene(cfg: DataConfig, split: str) -> Dataset:
    return OmniSceneBins(_existing_root(cfg), split, resolution=cfg.resolution)


@register("re10k")
def _open_re10k(cfg: DataConfig, split: str) -> Dataset:
    index = os.path.join(_existing_root(cfg), RE10K_EVALUATION_INDEX)
    if not os.path.isfile(index):
        raise ConfigError(f"data.root: the re10k kind reads its samples from {index!r}, which is missing")
    return Re10kDataset(cfg.root, split, evaluation_index=index)


@register("online")
def _open_online(cfg: DataConfig, split: str) -> Dataset:
    if cfg.resolution is None:
        raise ConfigError("data.resolution: the online data kind needs (H, W), e.g. [224, 400]")
    return open_online(cfg.online, split, scene_dir=cfg.root, resolution=tuple(cfg.resolution))


__all__ = ["DATASETS", "DataConfig", "DataKind", "at_root", "open_dataset", "register"]
