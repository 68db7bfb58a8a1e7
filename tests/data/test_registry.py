"""focusgs_warp.data.registry: one opener per data kind, one signature, errors that name the field."""

from __future__ import annotations

import pytest

from focusgs_warp.config import ConfigError
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.registry import DATASETS, DataConfig, DataKind, at_root, open_dataset, register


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


def test_at_root_reads_a_built_folder_where_an_online_run_would_make_streets(tiny_dataset, tmp_path):
    """--data of eval / render / view: an online-kind run given a `focusgs data build` folder reads its samples
    (kind synthetic, the rest of the config kept); given any other folder it stays online (its streets' folder)."""
    online = DataConfig(root="runs/streets", kind="online", resolution=(24, 40))
    cfg = at_root(online, tiny_dataset)
    assert cfg.kind is DataKind.SYNTHETIC and cfg.root == tiny_dataset and cfg.resolution == (24, 40)
    assert open_dataset(cfg, "test")[0].key == BenchmarkDataset(tiny_dataset, "test")[0].key
    streets = at_root(online, str(tmp_path))
    assert streets.kind is DataKind.ONLINE and streets.root == str(tmp_path)
    assert at_root(DataConfig(kind="omniscene"), tiny_dataset).kind is DataKind.OMNISCENE  # only online switches
