"""What may change between a run and its ``--resume``, and how the lr schedule stays continuous.

Per field of the run config (``config_dict``, the YAML tree) and of :class:`TrainerConfig`:

- **free** (:data:`TRAINER_FREE`, :data:`RUN_FREE`): bookkeeping that does not touch the maths
  (logging, checkpoint cadence, device, workers, ``data.root`` of a moved dataset) and ``max_steps``.
  The new values are recorded in the next checkpoint.
- ``max_steps``: the warm-up is unchanged; past it, the cosine is re-planned from the resumed step:
  it starts at the lr factor the old schedule had there and ends at ``min_lr_ratio`` at the new
  ``max_steps`` (:meth:`WarmupCosine.replanned`), so the lr is continuous. The re-planned schedule is
  stored in every later checkpoint, so resuming again reproduces it.
- **refused**: everything else (model, loss, lr and the other optimiser / schedule options, batch
  size, seed, AMP, data kind / split / resolution, row). Resuming with any of them changed raises a
  :class:`ResumeConfigError` that lists every changed field; nothing is written, so the checkpoint's
  config is never replaced by an incompatible one. To change them, start a new run (another
  ``out_dir``) from the weights.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping

from focusgs_warp.errors import UserError
from focusgs_warp.train.checkpoint import latest_intact_checkpoint
from focusgs_warp.train.schedule import WarmupCosine

TRAINER_FREE = frozenset({"max_steps", "log_every", "preview_every", "checkpoint_every", "keep_checkpoints",
                          "out_dir", "num_workers", "progress_bar", "tensorboard", "device",
                          "find_unused_parameters", "init_from"})
"""TrainerConfig fields that may change on resume (``init_from`` is read only by a fresh run)."""
RUN_FREE = frozenset({"data.root", "data.eval_split", "model.backbone.weights_path"})
"""Run-config fields outside ``trainer`` that may change on resume (a moved dataset, the eval split, the
path of the pretrained backbone weights, which are read only at initialisation)."""


class ResumeConfigError(UserError):
    """A resumed run's config differs from its checkpoint's in fields that cannot change mid-run."""


def flatten(tree, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists and scalars are leaves)."""
    if not isinstance(tree, Mapping):
        return {prefix: tree}
    out = {}
    for key, value in tree.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, name))
        else:
            out[name] = value
    return out


def _norm(value):
    return [_norm(v) for v in value] if isinstance(value, (list, tuple)) else value


def refused_changes(saved_trainer: Mapping | None, trainer: Mapping, saved_config: Mapping | None,
                    config: Mapping | None) -> list[tuple[str, object, object]]:
    """``(dotted field, saved value, new value)`` of every change that may not happen on resume."""
    changes = {}
    if saved_trainer:
        for key, value in trainer.items():
            if key not in TRAINER_FREE and key in saved_trainer and _norm(saved_trainer[key]) != _norm(value):
                changes[f"trainer.{key}"] = (saved_trainer[key], value)
    if saved_config and config:
        old, new = flatten(saved_config), flatten(config)
        missing = object()
        for key in sorted(set(old) | set(new)):
            if key in RUN_FREE or key.startswith("trainer."):
                continue  # trainer.* is compared above, from the TrainerConfig itself
            a, b = old.get(key, missing), new.get(key, missing)
            if _norm(a) != _norm(b):
                changes[key] = ("<absent>" if a is missing else a, "<absent>" if b is missing else b)
    return [(k, *v) for k, v in sorted(changes.items())]


def check_resume_config(path: str, changes: list[tuple[str, object, object]]) -> None:
    """Raise :class:`ResumeConfigError` listing ``changes`` (no-op when empty)."""
    if changes:
        listing = "; ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changes)
        raise ResumeConfigError(
            f"--resume: {path} was trained with a different config in {len(changes)} field(s) that cannot change "
            f"mid-run: {listing}. Undo these changes, or start a new run in another trainer.out_dir")


def checkpoint_to_resume(checkpoint_dir: str, resume) -> str:
    """``resume=True``: the newest checkpoint of ``checkpoint_dir`` that reads completely (newer, unreadable
    ones are skipped with a warning naming each and why); otherwise ``resume`` is the path to use."""
    if resume is not True:
        return os.fspath(resume)
    path, skipped = latest_intact_checkpoint(checkpoint_dir)
    for bad, why in skipped:
        warnings.warn(f"resume: skipped {bad} ({why}); falling back to an older checkpoint", stacklevel=4)
    if path is None:
        raise FileNotFoundError(f"resume: no readable checkpoint in {checkpoint_dir}"
                                + (f" ({len(skipped)} unreadable)" if skipped else ""))
    return path


def schedule_to_dict(schedule: WarmupCosine) -> dict:
    return {"warmup_steps": schedule.warmup_steps, "total_steps": schedule.total_steps,
            "min_lr_ratio": schedule.min_lr_ratio, "anchor": list(schedule.anchor) if schedule.anchor else None}


def resumed_schedule(saved: Mapping | None, saved_trainer: Mapping | None, step: int,
                     current: WarmupCosine) -> WarmupCosine:
    """The schedule to continue with at ``step``: the checkpoint's (re-planned when max_steps changed).

    ``saved``: :func:`schedule_to_dict` from the checkpoint, or None (older checkpoints: rebuilt from
    their trainer options; without those, ``current`` is used as is).
    """
    if saved:
        anchor = tuple(saved["anchor"]) if saved.get("anchor") else None
        old = WarmupCosine(int(saved["warmup_steps"]), int(saved["total_steps"]), float(saved["min_lr_ratio"]),
                           (int(anchor[0]), float(anchor[1])) if anchor else None)
    elif saved_trainer and "max_steps" in saved_trainer:
        old = WarmupCosine(current.warmup_steps, int(saved_trainer["max_steps"]), current.min_lr_ratio)
    else:
        return current
    return old if old.total_steps == current.total_steps else old.replanned(step, current.total_steps)


__all__ = ["RUN_FREE", "TRAINER_FREE", "ResumeConfigError", "check_resume_config", "checkpoint_to_resume", "flatten",
           "refused_changes", "resumed_schedule", "schedule_to_dict"]
