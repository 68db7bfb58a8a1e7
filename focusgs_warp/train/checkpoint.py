"""Training checkpoints: atomic writes, exact restore (model, optimiser, schedule, scaler, RNG), rotation.

A checkpoint is one ``torch.save`` file of plain data (tensors, numbers, strings, lists, dicts), so it
loads with ``torch.load(weights_only=True)``: nothing in it can execute code. Keys:

- ``format`` (``FORMAT``), ``step`` (optimiser steps done), ``epoch``;
- ``model``: state_dict of the model (a DDP wrapper's ``.module``);
- ``optimizer`` / ``scheduler`` / ``scaler``: their state_dicts, or None;
- ``config``: the caller's plain-data config dict, or None;
- ``rng``: one RNG state dict (:func:`capture_rng_state`) or a list of them, one per distributed rank;
- ``extra``: caller's plain-data dict, or None.

Files are named ``step_00000042.pt`` inside a checkpoint folder (:func:`checkpoint_path`).
"""

from __future__ import annotations

import os
import random
import re
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from focusgs_warp.atomic import umask_mode
from focusgs_warp.errors import UserError, writing

FORMAT = "focusgs-train-checkpoint-v1"
_NAME = re.compile(r"^step_(\d{8,})\.pt$")


class CheckpointError(UserError):
    """A checkpoint file is unreadable, truncated, or not a checkpoint of this format."""


@dataclass(frozen=True)
class LoadedCheckpoint:
    """What :func:`load_checkpoint` read besides the states it restored in place."""

    path: str
    step: int
    epoch: int
    config: dict | None
    extra: dict | None
    rng: dict | list | None


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel / DataParallel wrapper (or the model itself)."""
    wrappers = (nn.parallel.DistributedDataParallel, nn.DataParallel)
    return model.module if isinstance(model, wrappers) else model


def capture_rng_state(*, generators: Mapping[str, torch.Generator] | None = None) -> dict:
    """RNG states of python ``random``, numpy's global RNG, torch CPU, every CUDA device and ``generators``.

    CUDA states are captured only when CUDA is initialised in this process (capturing would otherwise
    create a context on every GPU). Returns plain data (tensors, ints, strings, lists).
    """
    version, py_state, gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    state: dict[str, Any] = {
        "python": [version, list(py_state), gauss],
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np.asarray(np_state["state"]["key"], dtype=np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else [],
        "generators": {},
    }
    for name, gen in (generators or {}).items():
        if not isinstance(gen, torch.Generator):
            raise TypeError(f"generators[{name!r}]: expected a torch.Generator, got {type(gen).__name__}")
        state["generators"][name] = gen.get_state()
    return state


def restore_rng_state(state: Mapping, *, generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Set the RNGs captured by :func:`capture_rng_state` (and the named ``generators``) back.

    CUDA states are restored for min(saved, present) devices, with a warning when the counts differ.
    Raises ValueError when a requested generator has no saved state.
    """
    version, py_state, gauss = state["python"]
    random.setstate((version, tuple(py_state), gauss))
    np_s = state["numpy"]
    np.random.set_state({"bit_generator": np_s["bit_generator"], "has_gauss": np_s["has_gauss"],
                         "gauss": np_s["gauss"],
                         "state": {"key": np_s["key"].numpy().astype(np.uint32), "pos": np_s["pos"]}})
    torch.set_rng_state(state["torch"])
    cuda_states = list(state["cuda"])
    if cuda_states or (torch.cuda.is_available() and torch.cuda.is_initialized()):
        present = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if len(cuda_states) != present:
            warnings.warn(f"checkpoint holds CUDA RNG states of {len(cuda_states)} device(s), this process sees "
                          f"{present}: restoring the first {min(len(cuda_states), present)}", stacklevel=2)
        for index in range(min(len(cuda_states), present)):
            torch.cuda.set_rng_state(cuda_states[index], index)
    for name, gen in (generators or {}).items():
        if name not in state["generators"]:
            raise ValueError(f"generators: no saved state for {name!r} (saved: {sorted(state['generators'])})")
        gen.set_state(state["generators"][name])


def checkpoint_path(folder: str | os.PathLike, step: int) -> str:
    """``folder/step_<8-digit step>.pt``."""
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step: expected an int >= 0, got {step!r}")
    return os.path.join(os.fspath(folder), f"step_{step:08d}.pt")


def list_checkpoints(folder: str | os.PathLike) -> list[str]:
    """Checkpoint files of ``folder`` sorted by step (empty when the folder does not exist)."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        return []
    found = [(int(m.group(1)), name) for name in os.listdir(folder) if (m := _NAME.match(name))]
    return [os.path.join(folder, name) for _, name in sorted(found)]


def latest_checkpoint(folder: str | os.PathLike) -> str | None:
    """Path of the highest-step checkpoint in ``folder``, or None when there is none."""
    found = list_checkpoints(folder)
    return found[-1] if found else None


def prune_checkpoints(folder: str | os.PathLike, *, keep: int) -> list[str]:
    """Delete all but the ``keep`` highest-step checkpoints of ``folder``; returns the deleted paths."""
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"keep: expected an int >= 1, got {keep!r}")
    doomed = list_checkpoints(folder)[:-keep]
    for path in doomed:
        os.remove(path)
    return doomed


def remove_temp_files(folder: str | os.PathLike) -> list[str]:
    """Delete the ``.tmp-*.pt`` files a killed checkpoint write left in ``folder``; returns their paths.

    Call it only while no other process writes checkpoints into ``folder`` (the trainer does so at start).
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        return []
    doomed = [os.path.join(folder, n) for n in sorted(os.listdir(folder))
              if n.startswith(".tmp-") and n.endswith(".pt")]
    for path in doomed:
        os.remove(path)
    return doomed


def _atomic_torch_save(obj: dict, path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=folder)
    try:
        with writing(path), os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, umask_mode(0o666))  # mkstemp creates 0600; a checkpoint gets the user's umask
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    try:  # make the rename itself durable (POSIX; not possible on every filesystem / OS)
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)



INFERENCE_EXTRA = ("init_seed", "backbone_init", "lpips")
"""The ``extra`` entries a weights-only export keeps (what the run used), beside resolution and source."""


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, *, half: bool = False) -> dict:
    """Write ``src`` (a training checkpoint) as weights + run config only, for inference (``model_from_checkpoint``
    reads it; ``--resume`` cannot): optimizer, schedule and RNG states are dropped, floating weights become
    float16 with ``half``. Atomic; returns what was written."""
    ckpt = read_checkpoint(src)
    model = {k: (v.half() if half and v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    extra = ckpt.get("extra") or {}
    slim = {"format": FORMAT, "model": model, "config": ckpt["config"], "step": ckpt["step"],
            "extra": {"resolution": list(ckpt["config"]["data"]["resolution"]), "source": os.path.basename(src),
                      **{k: extra[k] for k in INFERENCE_EXTRA if k in extra}}}
    _atomic_torch_save(slim, os.fspath(dst))
    return slim


def latest_intact_checkpoint(folder: str | os.PathLike) -> tuple[str | None, list[tuple[str, str]]]:
    """The newest checkpoint of ``folder`` that reads completely, and the newer ones skipped, with why.

    Returns ``(path or None, [(skipped path, reason), ...])``. Each candidate is read in full (the
    zip archive's records are checked by ``torch.load``), newest first.
    """
    skipped = []
    for path in reversed(list_checkpoints(folder)):
        try:
            read_checkpoint(path)
        except CheckpointError as exc:
            skipped.append((path, str(exc).split(": ", 1)[-1]))
            continue
        return path, skipped
    return None, skipped


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    scaler: torch.amp.GradScaler | None = None,
    step: int,
    epoch: int = 0,
    config_dict: Mapping | None = None,
    rng: dict | list | None = None,
    extra: Mapping | None = None,
    keep_last: int | None = None,
) -> str:
    """Write a checkpoint atomically (temp file in the same folder, fsync, os.replace); returns ``path``.

    ``rng``: a :func:`capture_rng_state` dict, or a list of them (one per rank); None captures this
    process's RNG states now. ``keep_last``: afterwards delete all but the ``keep_last`` newest
    ``step_*.pt`` files of the folder (None keeps all).
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model: expected a torch.nn.Module, got {type(model).__name__}")
    for name, value in (("step", step), ("epoch", epoch)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name}: expected an int >= 0, got {value!r}")
    state = {
        "format": FORMAT,
        "step": step,
        "epoch": epoch,
        "model": unwrap_model(model).state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "scaler": scaler.state_dict() if scaler is not None else None,
        "config": dict(config_dict) if config_dict is not None else None,
        "rng": rng if rng is not None else capture_rng_state(),
        "extra": dict(extra) if extra is not None else None,
    }
    path = os.fspath(path)
    _atomic_torch_save(state, path)
    if keep_last is not None:
        prune_checkpoints(os.path.dirname(os.path.abspath(path)), keep=keep_last)
    return path


def read_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> dict:
    """The raw checkpoint dict. Raises FileNotFoundError / CheckpointError naming ``path``."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, ... for bad files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: expected a checkpoint of format {FORMAT!r}, got {found!r}")
    return state


def load_checkpoint(
    path: str | os.PathLike,
    *,
    model: nn.Module | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    scaler: torch.amp.GradScaler | None = None,
    restore_rng: bool = True,
    rank: int = 0,
    generators: Mapping[str, torch.Generator] | None = None,
    strict: bool = True,
    map_location: str | torch.device = "cpu",
) -> LoadedCheckpoint:
    """Restore the given objects from a checkpoint in place and return its metadata.

    Tensors are read to ``map_location`` and copied into the model's own devices by ``load_state_dict``
    (optimizer states follow their parameters' devices). With ``restore_rng`` the RNG states are set
    back (entry ``rank`` when the checkpoint holds one state per rank; entry 0 with a warning when it
    holds fewer). An object passed here whose state the checkpoint lacks raises CheckpointError.
    """
    state = read_checkpoint(path, map_location=map_location)
    path = os.fspath(path)
    try:
        if model is not None:
            unwrap_model(model).load_state_dict(state["model"], strict=strict)
        for name, obj in (("optimizer", optimizer), ("scheduler", scheduler), ("scaler", scaler)):
            if obj is not None:
                if state[name] is None:
                    raise CheckpointError(f"{path}: holds no {name} state")
                obj.load_state_dict(state[name])
    except (RuntimeError, KeyError, ValueError) as exc:
        if isinstance(exc, CheckpointError):
            raise
        raise CheckpointError(f"{path}: does not match the objects to restore ({exc})") from exc
    rng = state["rng"]
    if restore_rng and rng is not None:
        if isinstance(rng, list):
            if rank >= len(rng):
                warnings.warn(f"{path}: holds RNG states of {len(rng)} rank(s), rank {rank} takes rank 0's",
                              stacklevel=2)
            rng = rng[rank] if rank < len(rng) else rng[0]
        restore_rng_state(rng, generators=generators)
    return LoadedCheckpoint(path=path, step=int(state["step"]), epoch=int(state["epoch"]),
                            config=state["config"], extra=state["extra"], rng=state["rng"])


def init_weights(model: nn.Module, path: str | os.PathLike) -> dict[str, list[str]]:
    """Copy into ``model`` the weights of a checkpoint (a training one or an :func:`export_weights` file) whose
    names and shapes match: a fresh run starting from another run's weights (``trainer.init_from``).

    Entries of equal name and shape are copied (cast to the model's dtype: a float16 export loads into float32);
    a name present in both with another shape raises CheckpointError naming it; names on one side only are
    returned, not loaded: ``{"loaded", "missing" (the model's, left as initialised), "unexpected" (the file's)}``.
    """
    path = os.fspath(path)
    saved = read_checkpoint(path)["model"]
    own = unwrap_model(model).state_dict()
    wrong = [f"{k} {list(saved[k].shape)} vs {list(v.shape)}" for k, v in own.items()
             if k in saved and saved[k].shape != v.shape]
    if wrong:
        raise CheckpointError(f"{path}: {len(wrong)} weight(s) of another shape than the model's (file vs model): "
                              + "; ".join(wrong[:5]) + (" ..." if len(wrong) > 5 else ""))
    loaded = [k for k in own if k in saved]
    with torch.no_grad():
        for k in loaded:
            own[k].copy_(saved[k])
    return {"loaded": loaded, "missing": [k for k in own if k not in saved],
            "unexpected": [k for k in saved if k not in own]}


__all__ = [
    "FORMAT", "CheckpointError", "LoadedCheckpoint", "capture_rng_state", "checkpoint_path", "export_weights",
    "init_weights",
    "latest_checkpoint",
    "latest_intact_checkpoint", "list_checkpoints", "load_checkpoint", "prune_checkpoints", "read_checkpoint",
    "remove_temp_files", "restore_rng_state",
    "save_checkpoint", "unwrap_model",
]
