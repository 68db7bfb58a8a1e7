"""A trained model back from a ``focusgs train`` checkpoint, for every command (eval, render, view, demo,
notebooks) without importing the training loop."""

from __future__ import annotations

import dataclasses

import torch

from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.train.checkpoint import CheckpointError, read_checkpoint
from focusgs_warp.train.run import RunConfig, run_config_from_dict


def default_device() -> torch.device:
    """CUDA when present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def model_from_checkpoint(path: str, *, device="cpu", compile: str = "") -> tuple[FocusGS, RunConfig, dict]:
    """Rebuild the model of a ``focusgs train`` checkpoint and load its weights: ``(model, config, checkpoint)``.

    ``compile`` is the U-Net's ``torch.compile`` backend of the rebuilt model (``model.pixel.compile``), eager by
    default whatever the run trained with: compiling is how a run executed, not what it learned, and a run
    compiled on a GPU machine must still load where inductor has no C++ compiler. The returned config says which.
    """
    ckpt = read_checkpoint(path, map_location="cpu")
    if not ckpt.get("config"):
        raise CheckpointError(f"{path}: checkpoint has no run config (was it written by `focusgs train`?)")
    cfg = run_config_from_dict(ckpt["config"])
    if cfg.model.pixel.compile != compile:
        pixel = dataclasses.replace(cfg.model.pixel, compile=compile)
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, pixel=pixel))
    model = FocusGS(cfg.model, restore=True)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg, ckpt


__all__ = ["default_device", "model_from_checkpoint"]
