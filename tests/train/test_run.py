"""Tests for the run configs: focusgs_warp.presets composes focusgs_warp/configs (defaults <- base <- scale <-
row), every file is checked on its own, and focusgs_warp.train.run loads stored configs."""

import copy
import os
import shutil

import pytest
import yaml

from focusgs_warp import paper
from focusgs_warp.config import ConfigError, from_dict, merge, to_dict
from focusgs_warp.configs import CONFIG_DIR, ROWS, SCALES
from focusgs_warp.model.deformable_attention import KeyPointBackend, Sampler
from focusgs_warp.presets import compose, load_run_config, preset, run_preset, scaled_queries
from focusgs_warp.train.resume import refused_changes
from focusgs_warp.train.run import RunConfig, config_yaml, migrate_run_config


def _leaves(d: dict, prefix: str = "") -> dict:
    """``{"a.b": value}`` of a nested plain dict (a removed section is a leaf ``None``)."""
    out = {}
    for k, v in d.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}": v})
    return out


def _copy_configs(tmp_path) -> str:
    root = str(tmp_path / "configs")
    shutil.copytree(CONFIG_DIR, root, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    return root


def _replace(root: str, name: str, old: str, new: str) -> None:
    """Edit one file of ``root`` as a person would: ``old`` (which must be there) becomes ``new``."""
    path = os.path.join(root, name)
    with open(path) as f:
        text = f.read()
    assert old in text
    with open(path, "w") as f:
        f.write(text.replace(old, new))


def test_the_rows_and_scales_are_the_files():
    """ROWS / SCALES are the YAML files' names: adding a row or a scale is adding one file."""
    assert set(ROWS) == {"pixel_baseline", "depth_init", "random_completion", "focusgs", "mask_random",
                         "mask_rgb_edge", "mask_learned", "mask_oracle", "no_self_context", "no_cross_view",
                         "omni_like"}
    assert set(SCALES) == {"paper", "gpu", "cpu", "tiny"}


@pytest.mark.parametrize("scale", SCALES)
def test_every_row_composes_and_loads_at_every_scale(scale):
    """Every row builds at every scale, names itself and its run folder, and keeps the paper's queries per pixel."""
    for row in ROWS:
        cfg = run_preset(row, scale)
        assert isinstance(cfg, RunConfig) and cfg.row == row and cfg.trainer.out_dir == f"runs/{scale}/{row}"
        assert cfg.model == preset(row, scale=scale)
        if cfg.model.completion is not None:
            assert cfg.model.completion.n_queries == scaled_queries(paper.N_QUERIES, *cfg.data.resolution)
    assert run_preset("focusgs", "paper").model.completion.n_queries == paper.N_QUERIES
    assert run_preset("focusgs", "paper").data.resolution == paper.RESOLUTION


@pytest.mark.parametrize("scale, fused", [("paper", True), ("gpu", True), ("cpu", False), ("tiny", False)])
def test_the_fused_attention_is_the_default_where_it_was_measured_faster(scale, fused):
    """The Warp sampler and key points at the paper and gpu scales (timed faster on GPUs, 2026-12-21 / 12-25); the
    torch path at the CPU scales, where the two take the same time and the tests' references are torch."""
    attention = run_preset("focusgs", scale).model.completion.attention
    assert attention.sampler is (Sampler.WARP if fused else Sampler.TORCH)
    assert attention.key_points is (KeyPointBackend.WARP if fused else KeyPointBackend.TORCH)


def test_a_written_config_loads_back_as_a_whole_file(tmp_path):
    """``focusgs train --print-config`` output is a whole run config: as ``--config`` it loads to the same config."""
    path = tmp_path / "run.yaml"
    cfg = run_preset("omni_like", "tiny")
    path.write_text(config_yaml(cfg))
    assert load_run_config(str(path)) == cfg


def test_a_hand_edit_of_a_row_file_changes_exactly_that_value(tmp_path):
    """One line in row/no_cross_view.yaml changes that row at every scale and nothing else."""
    root = _copy_configs(tmp_path)
    _replace(root, "row/no_cross_view.yaml", "use_cross_view: false", "use_cross_view: false\n    n_blocks: 2")
    for scale in SCALES:
        before = _leaves(to_dict(run_preset("no_cross_view", scale)))
        after = _leaves(to_dict(run_preset("no_cross_view", scale, root=root)))
        assert {k for k in after if after[k] != before[k]} == {"model.completion.n_blocks"}
        assert after["model.completion.n_blocks"] == 2
        assert run_preset("focusgs", scale, root=root) == run_preset("focusgs", scale)


def test_a_scale_file_changes_every_row_and_the_computed_queries_follow_its_resolution(tmp_path):
    """data.resolution of a scale sets every completion row's N_q (unless a file states it); out_dir too."""
    root = _copy_configs(tmp_path)
    _replace(root, "scale/tiny.yaml", "resolution: [56, 100]", "resolution: [112, 200]")
    for row in ROWS:
        cfg = run_preset(row, "tiny", root=root)
        assert cfg.data.resolution == (112, 200)
        assert cfg.model.completion is None or cfg.model.completion.n_queries == 15_000
    with open(os.path.join(root, "row/focusgs.yaml"), "a") as f:
        f.write("model:\n  completion:\n    n_queries: 999\ntrainer:\n  out_dir: here\n")
    cfg = run_preset("focusgs", "tiny", root=root)
    assert cfg.model.completion.n_queries == 999 and cfg.trainer.out_dir == "here"


def test_the_scale_specific_part_of_a_row_applies_at_its_scale_only():
    """omni_like's at_scale.<scale> volume: the paper scale keeps the VolumeBranchConfig defaults."""
    assert run_preset("omni_like", "paper").model.volume.grid == (192, 192, 16)
    assert run_preset("omni_like", "cpu").model.volume.grid == (96, 96, 16)
    assert run_preset("omni_like", "tiny").model.volume.grid == (48, 48, 16)
    assert compose("focusgs", "tiny")["model"].get("volume") is None


@pytest.mark.parametrize("name, change, needle", [
    ("row/mask_oracle.yaml", {"model": {"completion": {"n_querys": 5}}}, r"model\.completion\.n_querys: unknown key"),
    ("scale/cpu.yaml", {"extra": 1}, r"extra: unknown key"),
    ("base.yaml", {"model": {"backbone": {"fpn_channels": "many"}}},
     r"model\.backbone\.fpn_channels: expected int, got str"),
    ("row/omni_like.yaml", {"at_scale": {"huge": {}}}, r"at_scale\.huge: unknown scale"),
    ("row/omni_like.yaml", {"at_scale": {"cpu": {"model": {"volume": {"gird": [1, 1, 1]}}}}},
     r"at_scale\.cpu\.model\.volume\.gird: unknown key"),
])
def test_a_bad_key_or_type_in_a_file_names_the_file_and_the_field(tmp_path, name, change, needle):
    """Each file is checked on its own: the error names the file and the dotted field path."""
    root = _copy_configs(tmp_path)
    path = os.path.join(root, name)
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    with open(path, "w") as f:
        yaml.safe_dump(merge(data, change), f)
    row = name[len("row/"):-len(".yaml")] if name.startswith("row/") else "focusgs"
    with pytest.raises(ConfigError, match=needle) as info:
        run_preset(row, "cpu", root=root)
    assert str(info.value).startswith(path)


def test_a_wrong_type_fails_in_the_loader_and_in_python():
    """The loader's type checks also run for a config built in Python (check_fields), with the same message."""
    from focusgs_warp.model.completion import CompletionConfig

    with pytest.raises(ConfigError, match=r"model\.completion\.n_blocks: expected int, got str"):
        run_preset("focusgs", "tiny", ["model.completion.n_blocks=four"])
    with pytest.raises(TypeError, match=r"^n_blocks: expected int, got str"):
        CompletionConfig(n_blocks="four")


def test_overrides_and_files_on_top_of_a_row(tmp_path):
    """--config FILE after the row, then overrides; typos and bad values name the dotted field."""
    changes = tmp_path / "changes.yaml"
    changes.write_text("trainer:\n  max_steps: 700\n")
    cfg = load_run_config(str(changes), ["trainer.seed=3"], row="focusgs", scale="tiny")
    assert (cfg.trainer.max_steps, cfg.trainer.seed, cfg.row) == (700, 3, "focusgs")
    assert load_run_config(str(changes)).trainer.max_steps == 700  # alone: over the dataclass defaults
    with pytest.raises(ConfigError, match=r"model\.completion\.n_querys: unknown key"):
        run_preset("focusgs", "tiny", ["model.completion.n_querys=5"])
    with pytest.raises(ConfigError, match=r"trainer\.max_steps: expected int"):
        run_preset("focusgs", "tiny", ["trainer.max_steps=many"])
    with pytest.raises(ConfigError, match=r"model\.query_source: expected one of \['manifold', "):
        run_preset("focusgs", "tiny", ["model.query_source=everywhere"])
    assert run_preset("focusgs", "tiny", ["model.completion=null"]).model.completion is None
    with pytest.raises(ConfigError, match="--row and --scale"):
        load_run_config(row="focusgs")
    with pytest.raises(ConfigError, match="scale: expected one of"):
        run_preset("focusgs", "huge")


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


def test_migrate_run_config_fills_fields_added_since_at_their_defaults():
    """A checkpoint written before an option existed (no ``model.completion.pixel_level``, ``loss.comp_off_last``,
    ``model.sky.*`` field) resumes: the migrated dict holds the defaults and no change is refused; setting the new
    option to something else on resume still is."""
    new = to_dict(run_preset("focusgs", "tiny", ["model.sky={}"]))
    old = copy.deepcopy(new)
    del old["model"]["completion"]["pixel_level"], old["loss"]["comp_off_last"]
    sky_field = next(iter(old["model"]["sky"]))
    del old["model"]["sky"][sky_field]
    assert {k for k, *_ in refused_changes(None, {}, old, new)} == {
        "model.completion.pixel_level", "loss.comp_off_last", f"model.sky.{sky_field}"}
    migrated = migrate_run_config(old)
    assert migrated == new and "pixel_level" not in old["model"]["completion"]  # the input is not changed
    # inside a section, the value the loader gives a missing key: the parent field's default ("cat"), not the class's
    bare = copy.deepcopy(new)
    del bare["model"]["completion"]["attention"]["residual"]
    filled = migrate_run_config(bare)["model"]["completion"]["attention"]["residual"]
    assert filled == "cat" == to_dict(from_dict(RunConfig, bare))["model"]["completion"]["attention"]["residual"]
    assert refused_changes(None, {}, migrated, new) == []
    changed = to_dict(run_preset("focusgs", "tiny", ["model.sky={}", "model.completion.pixel_level=true"]))
    assert [k for k, *_ in refused_changes(None, {}, migrated, changed)] == ["model.completion.pixel_level"]
