"""focusgs_warp.data.registry: one opener per data kind, one signature, errors that name the field."""

from __future__ import annotations

import pytest

from focusgs_warp.config import ConfigError
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.registry import DATASETS, DataConfig, DataKind, open_dataset, register


def test_every_kind_has_one_opener():
    """The closed set of ``data.kind`` and the registry's keys are the same; an unknown kind cannot register."""
    assert set(DATASETS) == set(DataKind)
    with pytest.raises(ValueError, match="kind"):
        register("no_such_kind")(lambda cfg, split: None)


def test_synthetic_opens_through_the_registry(tiny_dataset):
    ds = open_dataset(DataConfig(root=tiny_dataset, kind="synthetic"), "train")
    assert isinstance(ds, BenchmarkDataset) and len(ds) == 1


@pytest.mark.parametrize("kind", ["synthetic", "omniscene", "re10k"])
def test_a_missing_root_names_data_root(tmp_path, kind):
    with pytest.raises(ConfigError, match="data.root"):
        open_dataset(DataConfig(root=str(tmp_path / "missing"), kind=kind), "test")


def test_re10k_without_its_evaluation_index_names_the_file(tmp_path):
    with pytest.raises(ConfigError, match="evaluation_index.json"):
        open_dataset(DataConfig(root=str(tmp_path), kind="re10k"), "test")
