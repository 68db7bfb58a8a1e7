"""focusgs_warp.restore: checkpoints of this and earlier layouts load without the training loop."""

from __future__ import annotations

import subprocess
import sys

import torch

from focusgs_warp.config import to_dict
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.presets import run_preset
from focusgs_warp.restore import model_from_checkpoint
from focusgs_warp.train.checkpoint import FORMAT


def _old_layout(weight: float) -> dict:
    """A config dict as written before the query-source refactor: the learned mask's weight in the model."""
    old = to_dict(run_preset("mask_learned", "tiny"))
    old["loss"].pop("learned_mask_weight")
    old["model"]["ambiguity"]["learned_mask_weight"] = weight
    return old


def test_a_checkpoint_with_the_old_config_layout_loads(tmp_path):
    """``model.ambiguity.learned_mask_weight`` of an old checkpoint becomes ``loss.learned_mask_weight``."""
    cfg = run_preset("mask_learned", "tiny")
    torch.manual_seed(0)
    model = FocusGS(cfg.model)
    path = tmp_path / "old.pt"
    torch.save({"format": FORMAT, "step": 1, "model": model.state_dict(), "config": _old_layout(0.3)},
               path)
    loaded, loaded_cfg, _ = model_from_checkpoint(str(path))
    assert loaded_cfg.loss.learned_mask_weight == 0.3 and loaded_cfg.model == cfg.model
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))


def test_a_compiled_run_is_restored_eager_unless_asked(tmp_path):
    """``model.pixel.compile`` of the run is not inherited: the model comes back eager (or with the backend asked
    for), its weights the same either way."""
    cfg = run_preset("pixel_baseline", "tiny")
    torch.manual_seed(0)
    model = FocusGS(cfg.model)
    config = to_dict(cfg)
    config["model"]["pixel"]["compile"] = "aot_eager"
    path = tmp_path / "compiled.pt"
    torch.save({"format": FORMAT, "step": 1, "model": model.state_dict(), "config": config}, path)
    eager, eager_cfg, _ = model_from_checkpoint(str(path))
    assert eager_cfg.model.pixel.compile == "" and eager_cfg.model == cfg.model
    assert not hasattr(eager.pixel.unet, "_compiled_call_impl") or eager.pixel.unet._compiled_call_impl is None
    again, again_cfg, _ = model_from_checkpoint(str(path), compile="aot_eager")
    assert again_cfg.model.pixel.compile == "aot_eager" and again.pixel.unet._compiled_call_impl is not None
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), model.state_dict().values()))


def test_restoring_imports_no_training_loop():
    """Loading a checkpoint needs the run config, not the trainer (a fresh interpreter checks the imports)."""
    code = ("import sys, focusgs_warp.restore; "
            "sys.exit(int('focusgs_warp.train.trainer' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
