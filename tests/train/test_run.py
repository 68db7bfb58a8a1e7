"""Tests for focusgs_warp.train.run: the YAML configs mirror the presets and load strictly."""

import glob
import os

import pytest

from focusgs_warp.config import ConfigError, to_dict
from focusgs_warp.model.presets import ROWS
from focusgs_warp.train.resume import refused_changes
from focusgs_warp.train.run import SCALES, load_run_config, migrate_run_config, run_preset

CONFIGS = os.path.join(os.path.dirname(__file__), "..", "..", "configs")


@pytest.mark.parametrize("scale", sorted(SCALES))
def test_every_yaml_equals_its_preset(scale):
    """configs/<scale>/<row>.yaml loads to exactly run_preset(row, scale) (regenerate with scripts/make_configs.py)."""
    files = sorted(glob.glob(os.path.join(CONFIGS, scale, "*.yaml")))
    assert {os.path.basename(f)[:-5] for f in files} == set(ROWS)
    for path in files:
        row = os.path.basename(path)[:-5]
        assert load_run_config(path) == run_preset(row, scale), path


def test_unknown_or_bad_keys_fail_with_the_field_path(tmp_path):
    """A typo in a nested key or a wrong type names the dotted field."""
    path = os.path.join(CONFIGS, "tiny", "focusgs.yaml")
    with pytest.raises(ConfigError, match=r"model\.completion\.n_querys: unknown key"):
        load_run_config(path, ["model.completion.n_querys=5"])
    with pytest.raises(ConfigError, match=r"trainer\.max_steps: expected int"):
        load_run_config(path, ["trainer.max_steps=many"])
    with pytest.raises(ConfigError, match=r"model\.query_source: expected one of"):
        load_run_config(path, ["model.query_source=everywhere"])
    cfg = load_run_config(path, ["model.completion=null"])
    assert cfg.model.completion is None


def test_migrate_run_config_moves_the_learned_mask_weight():
    """An old dict's ``model.ambiguity.learned_mask_weight`` moves to ``loss``; today's dicts stay equal, so
    resuming an old checkpoint refuses no change (the trainer compares the migrated dict)."""
    new = to_dict(run_preset("mask_learned", "tiny"))
    assert migrate_run_config(new) == new
    old = to_dict(run_preset("mask_learned", "tiny"))
    old["model"]["ambiguity"]["learned_mask_weight"] = old["loss"].pop("learned_mask_weight")
    assert refused_changes(None, {}, old, new) != []
    migrated = migrate_run_config(old)
    assert migrated == new and "learned_mask_weight" in old["model"]["ambiguity"]  # the input is not changed
    assert refused_changes(None, {}, migrated, new) == []
