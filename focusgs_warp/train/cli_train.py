"""``focusgs train --row ROW --scale SCALE [--config FILE] [key.path=value ...]`` (or ``--config FILE`` alone).

The config: the table row at the scale (``focusgs_warp/configs``, composed by :mod:`focusgs_warp.presets`), then
the YAML file (a whole run config, or changes to the row), then the overrides; ``--print-config`` shows it.
CPU or CUDA (``--device``, default the best available); multi-GPU / multi-node under ``torchrun``
(NCCL on GPUs, Gloo on CPU), e.g. ``torchrun --nproc_per_node 2 -m focusgs_warp.cli train --row ...``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys

import torch

from focusgs_warp.config import to_dict
from focusgs_warp.configs import ROWS, SCALES
from focusgs_warp.data.registry import open_dataset
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.presets import load_run_config
from focusgs_warp.train.distributed import cleanup, exit_worker, setup_distributed
from focusgs_warp.train.logging import normalize_image
from focusgs_warp.train.losses import FocusGSLoss
from focusgs_warp.train.objective import Objective
from focusgs_warp.train.run import config_yaml, migrate_run_config
from focusgs_warp.train.trainer import Trainer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--row", choices=ROWS, default=None, metavar="ROW",
                        help=f"table row, with --scale (focusgs_warp/configs/row/): {', '.join(ROWS)}")
    parser.add_argument("--scale", choices=SCALES, default=None, metavar="SCALE",
                        help=f"scale, with --row (focusgs_warp/configs/scale/): {', '.join(SCALES)}")
    parser.add_argument("--config", default=None,
                        help="run config YAML: a whole config, or with --row/--scale the changes to that row")
    parser.add_argument("--print-config", action="store_true", help="print the config as YAML and exit")
    parser.add_argument("--device", default=None, help="auto | cpu | cuda (overrides trainer.device)")
    parser.add_argument("--resume", nargs="?", const=True, default=False, type=_resume_file,
                        help="continue from the latest checkpoint in trainer.out_dir, or from the given file")
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. trainer.max_steps=200")


def _resume_file(value: str) -> str:
    """``--resume``'s optional file. An override written right after it (``--resume data.kind=online``) would be
    taken for the file and dropped from the overrides; refuse it by name instead."""
    if "=" in value and not os.path.exists(value):
        raise argparse.ArgumentTypeError(
            f"expected a checkpoint file, got {value!r}, which looks like a config override: put --resume after "
            "the overrides, or give the file")
    return value


def make_loss_fn(objective):
    """Average the objective over the samples of a batch (a list of Samples)."""
    def loss_fn(model, batch):
        total, scalars = None, {}
        for sample in batch:
            loss, s = objective(model, sample)
            total = loss if total is None else total + loss
            for k, v in s.items():
                scalars[k] = scalars.get(k, 0.0) + v / len(batch)
        return total / len(batch), scalars
    return loss_fn


def preview(model, batch) -> dict:
    """First target view's render, its depth and the first input view's query mask."""
    sample = batch[0]
    recon = model(sample)
    out = recon.render(sample.targets.select([0]))
    images = {"render": out.rgb[0].clamp(0, 1).permute(2, 0, 1), "target": sample.targets.images[0].permute(2, 0, 1),
              "depth": normalize_image(out.depth[0])}
    if recon.mask is not None:
        images["mask"] = recon.mask[0].float()
    return images


def build_model(cfg):
    """The run's model, initialised from ``trainer.seed`` (the same weights in every run of a config).

    torch seeds its default generator randomly at import, so the seed is set here, before any
    parameter is drawn; every rank draws the same initial weights. Returns ``(model, init_seed)``.
    """
    init_seed = cfg.trainer.seed
    torch.manual_seed(init_seed)
    return FocusGS(cfg.model), init_seed


def provenance(model, loss) -> dict:
    """What a run really used, for its checkpoints: the backbone's initialisation and whether LPIPS is in the
    loss (``"vgg:<path>"``, ``"off"`` by config, or ``"unavailable: <reason>"`` when dropped with a warning)."""
    cfg = loss.config
    if not cfg.uses_lpips:
        lpips = "off"
    elif loss.lpips is not None:
        lpips = f"vgg:{cfg.vgg_weights or 'found locally'}"
    else:
        lpips = f"unavailable: {loss.lpips_reason}"
    return {"backbone_init": model.backbone.initialisation, "lpips": lpips}


def main(args) -> int:
    cfg = load_run_config(args.config, args.overrides, row=args.row, scale=args.scale)
    if args.device is not None:
        cfg = dataclasses.replace(cfg, trainer=dataclasses.replace(cfg.trainer, device=args.device))
    if args.print_config:
        print(config_yaml(cfg), end="")
        return 0
    _show_trainer_log()
    info = setup_distributed(cfg.trainer.device)
    try:
        code = _train(args, cfg, info)
    finally:
        cleanup()
    if info.distributed:  # a torchrun worker leaves without interpreter finalization (exit_worker says why)
        exit_worker(code)
    return code


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is when a record comes (as ``logging.lastResort`` does), not to the stream
    of the first call: a second in-process ``main`` (tests, notebooks) may have replaced it."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def _show_trainer_log() -> None:
    """The trainer's INFO lines (init_from's report, "resumed from", the final checksum) on stderr, once."""
    logger = logging.getLogger("focusgs_warp.train")
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def _train(args, cfg, info) -> int:
    """Build the data, model and loss of ``cfg``, fit, and return the exit status (128 + signal if stopped)."""
    dataset = open_dataset(cfg.data, cfg.data.train_split)
    model, init_seed = build_model(cfg)
    loss = FocusGSLoss(cfg.loss)
    trainer = None
    objective = Objective(loss.to(info.device), progress=lambda: (trainer.step, trainer.cfg.max_steps))
    extra = {"init_seed": init_seed, **provenance(model, loss)}
    trainer = Trainer(model, dataset, make_loss_fn(objective), cfg.trainer, collate_fn=list, preview_fn=preview,
                      config_dict=to_dict(cfg), extra=extra, dist_info=info,
                      migrate_config=migrate_run_config)
    result = trainer.fit(resume=args.resume)
    if result.interrupted:
        name = signal.Signals(result.stop_signal).name
        if info.rank == 0:
            print(f"interrupted by {name} at step {result.step} of {cfg.trainer.max_steps}: saved "
                  f"{result.checkpoint}; continue with --resume", file=sys.stderr)
        return 128 + int(result.stop_signal)  # 143 (SIGTERM) / 130 (SIGINT): `train && eval` stops here
    if info.rank == 0:
        print(f"finished at step {result.step}; checkpoint: {result.checkpoint}")
    return 0
