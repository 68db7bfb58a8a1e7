"""scripts/equal_steps.py picks the highest step every row has a checkpoint for (a step-count comparison)."""

import os

import pytest


def _touch(folder, steps):
    os.makedirs(folder, exist_ok=True)
    for s in steps:
        open(os.path.join(folder, f"step_{s:08d}.pt"), "wb").close()
    open(os.path.join(folder, "notes.txt"), "w").close()  # not a checkpoint: ignored


def test_the_highest_shared_step_is_chosen(tmp_path, load_script):
    mod = load_script("equal_steps")
    _touch(tmp_path / "focusgs", [100, 200, 300, 551])
    _touch(tmp_path / "pixel_baseline", [100, 200, 300, 400, 1700, 1789])
    steps = {row: mod.checkpoint_steps(str(tmp_path / row)) for row in ("focusgs", "pixel_baseline")}
    assert sorted(steps["focusgs"]) == [100, 200, 300, 551]
    assert steps["pixel_baseline"][1789].endswith("step_00001789.pt")
    assert mod.common_step(steps) == 300


def test_no_shared_step_names_the_rows(tmp_path, load_script):
    mod = load_script("equal_steps")
    _touch(tmp_path / "a", [551])
    _touch(tmp_path / "b", [500, 1000])
    steps = {row: mod.checkpoint_steps(str(tmp_path / row)) for row in ("a", "b")}
    with pytest.raises(SystemExit, match=r"--rows: no step with a checkpoint in every row.*'a': \[551\]"):
        mod.common_step(steps)
