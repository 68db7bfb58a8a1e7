"""A model-agnostic training loop: AdamW + warm-up/cosine, AMP, clipping, DDP, logs, exact resume.

The model is any ``nn.Module``; the objective is ``loss_fn(model, batch) -> (loss, scalars)`` where
``loss`` is a 0-dim tensor and ``scalars`` a ``dict[str, float]`` to log. ``model`` is the
DistributedDataParallel wrapper under ``torchrun`` (gradients are synchronised only through its
``__call__``, so call ``model(...)`` for the forward pass; use
``focusgs_warp.train.checkpoint.unwrap_model(model)`` for attributes).

Exact resume: the data order of epoch ``e`` is a pure function of (seed, e, rank) (DistributedSampler,
also for one process), a resumed run skips the batches of the epoch already consumed without loading
them, and the checkpoint holds every rank's RNG state captured at the step boundary, plus optimiser,
schedule and grad-scaler states. With ``num_workers=0`` a resumed run therefore reproduces an
uninterrupted one bit for bit on CPU (on CUDA up to non-deterministic kernels). With workers, the data
order is still exact, but random augmentation inside workers is seeded per (seed, epoch, rank) and
restarts, not continues, mid-epoch.

Stopping: SIGTERM or a first Ctrl-C (SIGINT) asks the loop to stop after the current step; every rank
agrees on the stop step, a checkpoint is written and :meth:`Trainer.fit` returns with
``interrupted=True`` and the signal in ``stop_signal`` (``focusgs train`` then exits 143 / 130). A second Ctrl-C, or a KeyboardInterrupt raised anywhere in the step (e.g. from
``loss_fn``), writes a checkpoint of the last completed step (rank 0, if the optimiser update was not
under way) and re-raises.
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import logging
import math
import os
import random
import re
import signal
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from focusgs_warp.precision import autocast
from focusgs_warp.precision import configure as configure_precision
from focusgs_warp.train import distributed as du
from focusgs_warp.errors import UserError
from focusgs_warp.train import resume as resume_policy
from focusgs_warp.train.checkpoint import (capture_rng_state, checkpoint_path, init_weights, latest_checkpoint,
                                           load_checkpoint, read_checkpoint, remove_temp_files, save_checkpoint)
from focusgs_warp.train.logging import TrainLogger
from focusgs_warp.train.schedule import WarmupCosine, param_groups
from focusgs_warp.train.trainer_config import TrainerConfig

log = logging.getLogger("focusgs_warp.train")

LossFn = Callable[[nn.Module, object], tuple[torch.Tensor, Mapping[str, float]]]
PreviewFn = Callable[[nn.Module, object], Mapping[str, torch.Tensor]]


@dataclass(frozen=True)
class TrainResult:
    """How :meth:`Trainer.fit` ended."""

    step: int
    """Optimiser steps done in total."""
    epoch: int
    """Epoch of the last step."""
    interrupted: bool
    """Stopped early by SIGTERM / Ctrl-C (a checkpoint of ``step`` was written)."""
    checkpoint: str | None
    """Last checkpoint written by this run (None on ranks other than 0 or when none was written)."""
    scalars: dict
    """Last logged scalars (means over the logging window and over ranks)."""
    checksum: tuple[float, str]
    """:func:`parameter_checksum` of the final parameters (equal on every rank)."""
    stop_signal: int | None = None
    """The signal that stopped the run (SIGTERM / SIGINT; SIGTERM when another rank received it), else None."""


def move_to_device(obj, device: torch.device):
    """Tensors, and objects with a ``.to(device)`` method (e.g. ``Sample``), inside dicts/lists/tuples."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, Mapping):
        return {k: move_to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        moved = [move_to_device(v, device) for v in obj]
        return type(obj)(*moved) if hasattr(obj, "_fields") else type(obj)(moved)
    if callable(getattr(obj, "to", None)):
        return obj.to(device)
    return obj


def _trainer_dict(cfg: TrainerConfig) -> dict:
    """The trainer options as a checkpoint stores them: ``dataclasses.asdict`` with enums as their values, so the
    checkpoint loads with ``weights_only=True`` (tuples stay tuples, as in the checkpoints written before)."""
    def plain(items):
        return {k: v.value if isinstance(v, enum.Enum) else v for k, v in items}
    return dataclasses.asdict(cfg, dict_factory=plain)


class _SkipSampler(Sampler):
    """``base`` without its first ``skip`` indices (the samples a resumed epoch already consumed)."""

    def __init__(self, base: Sampler) -> None:
        self.base = base
        self.skip = 0

    def __iter__(self):
        return itertools.islice(iter(self.base), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)


class _StopSignals:
    """SIGTERM / first SIGINT set ``requested``; a second SIGINT raises KeyboardInterrupt (main thread only)."""

    def __init__(self) -> None:
        self.requested = False
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum, frame) -> None:
        if signum == signal.SIGINT and self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum
        log.warning("%s received: stopping after this step (Ctrl-C again to abort now)",
                    signal.Signals(signum).name)

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


class Trainer:
    """Trains ``model`` on ``train_dataset`` by minimising ``loss_fn``; see the module docstring.

    Args:
        model: any nn.Module; moved to the rank's device.
        train_dataset: a map-style Dataset.
        loss_fn: ``loss_fn(model, batch) -> (loss 0-dim tensor, dict[str, float])``; ``batch`` is the
            collated batch moved to the device (:func:`move_to_device`).
        cfg: :class:`TrainerConfig`.
        collate_fn: DataLoader collate function (default: torch's default_collate).
        preview_fn: ``preview_fn(model, batch) -> dict[str, image]`` with images [3, H, W] or [H, W],
            float in [0, 1] or uint8; called on rank 0 every ``cfg.preview_every`` steps with the
            unwrapped model in eval mode, under no_grad and a forked RNG (training RNG untouched).
        config_dict: plain-data run config stored in every checkpoint (e.g. the whole YAML config);
            on resume it is compared with the checkpoint's (:mod:`focusgs_warp.train.resume`).
        extra: plain data stored in every checkpoint's ``extra`` (e.g. ``init_seed``).
        dist_info: from :func:`setup_distributed` (called with ``cfg.device`` when None).
        migrate_config: upgrades a checkpoint's stored ``config_dict`` to today's layout before the resume
            comparison (e.g. :func:`focusgs_warp.train.run.migrate_run_config`); None compares it as stored.
    """

    def __init__(self, model: nn.Module, train_dataset: Dataset, loss_fn: LossFn, cfg: TrainerConfig, *,
                 collate_fn: Callable | None = None, preview_fn: PreviewFn | None = None,
                 config_dict: Mapping | None = None, extra: Mapping | None = None,
                 dist_info: du.DistInfo | None = None, migrate_config: Callable[[Mapping], dict] | None = None) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"model: expected a torch.nn.Module, got {type(model).__name__}")
        if not isinstance(cfg, TrainerConfig):
            raise TypeError(f"cfg: expected a TrainerConfig, got {type(cfg).__name__}")
        for name, fn in (("loss_fn", loss_fn), ("collate_fn", collate_fn), ("preview_fn", preview_fn)):
            if fn is not None and not callable(fn):
                raise TypeError(f"{name}: expected a callable, got {type(fn).__name__}")
        if loss_fn is None:
            raise TypeError("loss_fn: expected a callable, got None")
        self.cfg, self.loss_fn, self.preview_fn = cfg, loss_fn, preview_fn
        self.config_dict = dict(config_dict) if config_dict is not None else None
        self.migrate_config = migrate_config
        self.extra = dict(extra) if extra is not None else {}
        self.info = dist_info if dist_info is not None else du.setup_distributed(cfg.device)
        self.device = self.info.device
        if cfg.amp and self.device.type != "cuda":
            raise ValueError(f"amp: mixed precision needs a CUDA device, got {self.device} (set amp=False)")
        configure_precision(cfg.precision)
        self.model = model.to(self.device)
        self.frozen = freeze(self.model, cfg.freeze)
        groups = param_groups(self.model, lr=cfg.lr, weight_decay=cfg.weight_decay,
                              backbone_prefixes=cfg.backbone_prefixes, backbone_lr_mult=cfg.backbone_lr_mult)
        self.optimizer = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.schedule = WarmupCosine(cfg.warmup_steps, cfg.max_steps, cfg.min_lr_ratio)
        self.scheduler = self.schedule.build(self.optimizer)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=cfg.amp)
        self._build_loader(train_dataset, collate_fn)
        self.checkpoint_dir = os.path.join(cfg.out_dir, "checkpoints")
        self.step = 0
        self._in_update = False
        self._rng_at_step: dict | None = None
        self._last_saved: tuple[int, str | None] = (-1, None)

    def _build_loader(self, dataset: Dataset, collate_fn: Callable | None) -> None:
        cfg, info = self.cfg, self.info
        if isinstance(dataset, torch.utils.data.IterableDataset) or not hasattr(dataset, "__len__"):
            raise TypeError(f"train_dataset: expected a map-style Dataset with __len__, got {type(dataset).__name__}")
        self.sampler = DistributedSampler(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                          seed=cfg.seed, drop_last=False)
        self._skip = _SkipSampler(self.sampler)
        self._loader_gen = torch.Generator()  # keeps DataLoader from drawing seeds from the global RNG
        self.loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=self._skip, drop_last=True,
                                 num_workers=cfg.num_workers, collate_fn=collate_fn,
                                 pin_memory=self.device.type == "cuda", generator=self._loader_gen)
        self.steps_per_epoch = len(self.sampler) // cfg.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError(f"batch_size: {cfg.batch_size} exceeds the {len(self.sampler)} samples per rank of "
                             f"train_dataset ({len(dataset)} samples over {info.world_size} rank(s))")

    # ----------------------------------------------------------------------------------------- fit
    def fit(self, *, resume: bool | str | os.PathLike = False) -> TrainResult:
        """Train up to ``cfg.max_steps``. ``resume``: True = latest checkpoint of out_dir, or a path."""
        if du.is_main_process():  # debris of a checkpoint write that was killed
            for path in remove_temp_files(self.checkpoint_dir):
                log.warning("removed %s (left by an interrupted checkpoint write)", path)
        if resume:
            self._resume(resume)
        else:
            self._start_fresh()
        self._train_mode()
        model = self._wrap()
        logger = TrainLogger(self.cfg.out_dir, enabled=du.is_main_process(), total=self.cfg.max_steps,
                             initial=self.step, progress=self.cfg.progress_bar, tensorboard=self.cfg.tensorboard)
        scalars: dict = {}
        try:
            with _StopSignals() as stop:
                interrupted, scalars = self._loop(model, logger, stop)
                signum = (stop.signum or signal.SIGTERM) if interrupted else None
        except KeyboardInterrupt:
            self._save_after_exception()
            raise
        finally:
            logger.close()
        if self._last_saved[0] != self.step:
            self.save()
        return self._finish(interrupted, scalars, signum)

    def _finish(self, interrupted: bool, scalars: dict, signum: int | None = None) -> TrainResult:
        checksum = du.parameter_checksum(self.model)
        if self.info.distributed:
            print(f"[rank {self.info.rank}/{self.info.world_size}] step {self.step} parameter checksum "
                  f"sum={checksum[0]:.17g} sha256={checksum[1]}", flush=True)
        else:
            log.info("step %d parameter checksum sum=%.17g sha256=%s", self.step, *checksum)
        path = self._last_saved[1] if du.is_main_process() else None
        return TrainResult(step=self.step, epoch=self.step // self.steps_per_epoch, interrupted=interrupted,
                           checkpoint=path, scalars=scalars, checksum=checksum, stop_signal=signum)

    def _start_fresh(self) -> None:
        found = latest_checkpoint(self.checkpoint_dir)
        if found is not None:
            raise UserError(f"trainer.out_dir: {self.cfg.out_dir!r} already holds checkpoints (latest {found}); "
                             "pass --resume (resume=True) to continue that run or choose another out_dir")
        seed = self.cfg.seed + self.info.rank  # different dropout / augmentation per rank
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        self.step = 0
        if self.cfg.init_from is not None:
            report = init_weights(self.model, self.cfg.init_from)
            log.info("init_from %s: %d weights loaded; %d of the model's not in it (left as initialised)%s; "
                     "%d of its not in the model", self.cfg.init_from, len(report["loaded"]), len(report["missing"]),
                     _few(report["missing"]), len(report["unexpected"]))

    def _train_mode(self) -> None:
        """Training mode, but the modules ``cfg.freeze`` covers stay in eval mode (BatchNorm statistics, dropout)."""
        self.model.train()
        for module in self.frozen:
            module.eval()

    def _wrap(self) -> nn.Module:
        if not self.info.distributed:
            return self.model
        ids = [self.device.index] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(self.model, device_ids=ids,
                                                   find_unused_parameters=self.cfg.find_unused_parameters)

    def _loop(self, model: nn.Module, logger: TrainLogger, stop: _StopSignals) -> tuple[bool, dict]:
        cfg, window, logged = self.cfg, {}, {}
        tic, tic_step = time.perf_counter(), self.step
        while self.step < cfg.max_steps:
            epoch, offset = divmod(self.step, self.steps_per_epoch)
            it = self._epoch_iterator(epoch, offset)
            for _ in range(offset, min(self.steps_per_epoch, offset + cfg.max_steps - self.step)):
                if self._stop_requested(stop):
                    self.save()
                    return True, logged
                self._rng_at_step = capture_rng_state()
                batch = move_to_device(next(it), self.device)
                scalars = self._train_step(model, batch)
                for key, value in scalars.items():  # (sum, count) per key: AMP-skipped steps lack grad_norm
                    total, n = window.get(key, (0.0, 0))
                    window[key] = (total + value, n + 1)
                logger.progress(1, loss=scalars["loss"])
                if self.step % cfg.log_every == 0 or self.step == cfg.max_steps:
                    rate = (self.step - tic_step) / max(time.perf_counter() - tic, 1e-9)
                    logged = self._log(logger, window, rate)
                    window, tic, tic_step = {}, time.perf_counter(), self.step
                if self.preview_fn is not None and cfg.preview_every and self.step % cfg.preview_every == 0:
                    self._preview(logger, batch)
                if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                    self.save()
            del it
        return False, logged

    def _epoch_iterator(self, epoch: int, offset: int):
        self.sampler.set_epoch(epoch)
        self._skip.skip = offset * self.cfg.batch_size
        self._loader_gen.manual_seed((self.cfg.seed * 1_000_003 + epoch) * 1009 + self.info.rank)
        return iter(self.loader)

    def _stop_requested(self, stop: _StopSignals) -> bool:
        return du.all_reduce_any(stop.requested) if self.info.distributed else stop.requested

    def _autocast(self):
        if self.cfg.amp:
            return torch.autocast(device_type=self.device.type, dtype=torch.float16)
        return autocast(self.device, self.cfg.precision)

    def _train_step(self, model: nn.Module, batch) -> dict[str, float]:
        cfg = self.cfg
        self.optimizer.zero_grad(set_to_none=True)
        with self._autocast():
            out = self.loss_fn(model, batch)
        loss, scalars = _check_loss_output(out)
        loss_value = float(loss.detach())
        if not cfg.amp and not math.isfinite(loss_value):
            raise FloatingPointError(f"loss_fn: returned a non-finite loss ({loss_value}) at step {self.step}")
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip if cfg.grad_clip > 0 else math.inf))
        finite = math.isfinite(grad_norm)
        if not cfg.amp and not finite:
            raise FloatingPointError(f"gradients: non-finite global norm ({grad_norm}) at step {self.step}")
        self._in_update = True
        self.scaler.step(self.optimizer)
        self.scaler.update()
        with warnings.catch_warnings():  # a step skipped by the scaler makes LambdaLR warn about call order
            warnings.filterwarnings("ignore", message=re.escape("Detected call of `lr_scheduler.step()`"))
            self.scheduler.step()
        self.step += 1
        self._in_update = False
        self._rng_at_step = None  # the state at the new step boundary is the current one
        out = {"loss": loss_value, **({"grad_norm": grad_norm} if finite else {}), **scalars}
        if cfg.amp:  # the scaler skips the update of a step with inf/NaN gradients (and lowers its scale)
            out["amp_skipped"] = 0.0 if finite else 1.0
        return out

    def _log(self, logger: TrainLogger, window: dict, rate: float) -> dict:
        means = du.all_reduce_mean({k: total / n for k, (total, n) in window.items()})
        for group in self.optimizer.param_groups:
            means[f"lr/{group.get('name', 'group')}"] = group["lr"]
        means["it_per_s"] = rate
        if self.cfg.amp:
            means["amp_scale"] = float(self.scaler.get_scale())
        logger.log_scalars(self.step, means)
        return means

    def _preview(self, logger: TrainLogger, batch) -> None:
        if not du.is_main_process():
            return
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices), torch.no_grad():
            self.model.eval()
            try:
                with self._autocast():
                    images = self.preview_fn(self.model, batch)
            finally:
                self._train_mode()
        if not isinstance(images, Mapping):
            raise TypeError(f"preview_fn: expected a dict of images, got {type(images).__name__}")
        logger.log_images(self.step, images)
        logger.flush()

    # ---------------------------------------------------------------------------------- checkpoints
    def _checkpoint_extra(self) -> dict:
        return {**self.extra, "steps_per_epoch": self.steps_per_epoch, "world_size": self.info.world_size,
                "trainer": _trainer_dict(self.cfg), "schedule": resume_policy.schedule_to_dict(self.schedule)}

    def _write_checkpoint(self, rngs: list) -> str:
        """Write the current step's checkpoint with the per-rank RNG states ``rngs`` (rank 0 only)."""
        return save_checkpoint(checkpoint_path(self.checkpoint_dir, self.step), model=self.model,
                               optimizer=self.optimizer, scheduler=self.scheduler, scaler=self.scaler,
                               step=self.step, epoch=self.step // self.steps_per_epoch,
                               config_dict=self.config_dict, rng=rngs, extra=self._checkpoint_extra(),
                               keep_last=self.cfg.keep_checkpoints)

    def save(self) -> str | None:
        """Write the checkpoint of the current step (collective: every rank must call it)."""
        rngs = du.all_gather_object(capture_rng_state())
        path = None
        if du.is_main_process():
            path = self._write_checkpoint(rngs)
        du.barrier()
        self._last_saved = (self.step, path)
        return path

    def _save_after_exception(self) -> None:
        """Best effort after a KeyboardInterrupt: no collectives (other ranks may be elsewhere)."""
        if self._in_update:
            log.warning("interrupted during the optimiser update of step %d: state is inconsistent, not saved; "
                        "resume from the last periodic checkpoint", self.step + 1)
            return
        if not du.is_main_process() or self._last_saved[0] == self.step:
            return
        rng = self._rng_at_step if self._rng_at_step is not None else capture_rng_state()
        path = self._write_checkpoint([rng])
        self._last_saved = (self.step, path)
        log.warning("interrupted: saved %s (step %d)", path, self.step)

    def _resume(self, resume: bool | str | os.PathLike) -> None:
        path = resume_policy.checkpoint_to_resume(self.checkpoint_dir, resume)
        saved = read_checkpoint(path)
        extra = saved.get("extra") or {}
        saved_config = saved.get("config")
        if saved_config and self.migrate_config is not None:
            saved_config = self.migrate_config(saved_config)
        changes = resume_policy.refused_changes(extra.get("trainer"), _trainer_dict(self.cfg),
                                                saved_config, self.config_dict)
        resume_policy.check_resume_config(path, changes)  # before anything is restored or written
        loaded = load_checkpoint(path, model=self.model, optimizer=self.optimizer, scheduler=self.scheduler,
                                 scaler=self.scaler, rank=self.info.rank)
        if (extra.get("steps_per_epoch"), extra.get("world_size")) != (self.steps_per_epoch, self.info.world_size):
            warnings.warn(f"{path}: saved with {extra.get('steps_per_epoch')} steps/epoch on "
                          f"{extra.get('world_size')} rank(s), now {self.steps_per_epoch} on "
                          f"{self.info.world_size}: the data order will differ from an uninterrupted run",
                          stacklevel=3)
        self._set_schedule(resume_policy.resumed_schedule(extra.get("schedule"), extra.get("trainer"), loaded.step,
                                                          self.schedule))
        self.step = loaded.step
        self._last_saved = (loaded.step, path)
        log.info("resumed from %s at step %d", path, loaded.step)

    def _set_schedule(self, schedule: WarmupCosine) -> None:
        """Use ``schedule`` from the current step on (the optimiser's current lr is left as restored)."""
        self.schedule = schedule
        self.scheduler.lr_lambdas = [lambda step: schedule(step) for _ in self.scheduler.lr_lambdas]


def freeze(model: nn.Module, prefixes) -> list[nn.Module]:
    """``requires_grad=False`` for the parameters whose names start with one of ``prefixes``; returns the modules
    they cover (name + "." starts with a prefix), which training keeps in eval mode. A prefix naming no parameter
    is a ValueError (a typo would otherwise train everything)."""
    if not prefixes:
        return []
    named = dict(model.named_parameters())
    for prefix in prefixes:
        if not any(name.startswith(prefix) for name in named):
            raise ValueError(f"freeze: prefix {prefix!r} names no parameter of the model "
                             f"(its top-level modules: {sorted({n.split('.')[0] for n in named})})")
    for name, param in named.items():
        if name.startswith(tuple(prefixes)):
            param.requires_grad_(False)
    return [m for name, m in model.named_modules() if name and (name + ".").startswith(tuple(prefixes))]


def _few(names: list[str]) -> str:
    return f" ({', '.join(names[:4])}{', ...' if len(names) > 4 else ''})" if names else ""


def _check_loss_output(out) -> tuple[torch.Tensor, dict[str, float]]:
    if not (isinstance(out, tuple) and len(out) == 2):
        raise TypeError(f"loss_fn: expected a (loss, scalars) tuple, got {type(out).__name__}")
    loss, scalars = out
    if not isinstance(loss, torch.Tensor) or loss.numel() != 1 or not loss.requires_grad:
        raise TypeError("loss_fn: expected loss to be a one-element tensor that requires grad, got "
                        + (f"shape {list(loss.shape)}, requires_grad={loss.requires_grad}"
                           if isinstance(loss, torch.Tensor) else type(loss).__name__))
    if not isinstance(scalars, Mapping):
        raise TypeError(f"loss_fn: expected scalars to be a dict[str, float], got {type(scalars).__name__}")
    try:
        values = {str(k): float(v) for k, v in scalars.items()}
    except (TypeError, ValueError) as exc:
        raise TypeError(f"loss_fn: scalars must be convertible to float ({exc})") from None
    for reserved in ("loss", "grad_norm", "amp_skipped"):
        if reserved in values:
            raise ValueError(f"loss_fn: scalars must not use the reserved key {reserved!r} (the trainer logs it)")
    return loss.reshape(()), values


__all__ = ["Trainer", "TrainResult", "move_to_device"]
