"""``focusgs eval --checkpoint CKPT [--data ROOT] [--split test]``: metrics JSON + markdown table."""

from __future__ import annotations

import argparse
import dataclasses
import os

import torch

from focusgs_warp.cli_types import count
from focusgs_warp.data.registry import DataKind, at_root, open_dataset
from focusgs_warp.errors import UserError
from focusgs_warp.eval.evaluate import evaluate
from focusgs_warp.eval.metrics import LpipsMetric
from focusgs_warp.precision import add_precision_argument, configure, resolve_precision
from focusgs_warp.report import write_json, write_text
from focusgs_warp.restore import default_device, model_from_checkpoint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a checkpoint written by focusgs train")
    parser.add_argument("--data", default=None, help="dataset root (default: the run config's data.root)")
    parser.add_argument("--split", default=None, help="split (default: the run config's data.eval_split)")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    parser.add_argument("--data-kind", default=None, choices=[k.value for k in DataKind],
                        help="kind of the --data dataset (default: the run config's data.kind; e.g. synthetic to score a model trained on the "
                        "online kind on a `focusgs data build` folder)")
    parser.add_argument("--limit", type=count(1), default=None, help="evaluate only the first N samples")
    parser.add_argument("--warmup", type=count(0), default=2, help="samples left out of the latency medians")
    add_precision_argument(parser)
    parser.add_argument("--vgg-weights", default=None, help="local VGG16 weights for LPIPS")
    parser.add_argument("--out", default=None, help="JSON path (default: next to the checkpoint); .md beside it")


def lpips_or_none(vgg_weights):
    metric = LpipsMetric(vgg_weights=vgg_weights)
    return (metric, "") if metric.available else (None, f"unavailable ({metric.reason})")


def main(args) -> int:
    device = torch.device(args.device) if args.device else default_device()
    precision = resolve_precision(args.precision, device, name="--precision")
    configure(precision)
    model, cfg, _ = model_from_checkpoint(args.checkpoint, device=device)
    data = at_root(cfg.data, args.data) if args.data else cfg.data
    if args.data_kind is not None:
        if args.data is None:
            raise UserError("--data-kind: give --data too (the folder of that kind of dataset)")
        data = dataclasses.replace(data, kind=DataKind(args.data_kind))
    dataset = open_dataset(data, args.split or data.eval_split)
    n = len(dataset) if args.limit is None else min(args.limit, len(dataset))
    lpips_fn, note = lpips_or_none(args.vgg_weights)
    if lpips_fn is not None:
        lpips_fn = lpips_fn.to(device)
    result = evaluate(model, (dataset[i] for i in range(n)), device=device, warmup=args.warmup,
                      lpips_fn=lpips_fn, lpips_note=note, precision=precision.value)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.checkpoint)), "eval.json")
    table = result.markdown(title=f"{cfg.row} ({os.path.basename(args.checkpoint)})")
    print(table, flush=True)  # first: a failed write below must not lose the computed metrics
    write_json(out, {"checkpoint": os.path.abspath(args.checkpoint), "row": cfg.row, **result.to_dict()})
    write_text(os.path.splitext(out)[0] + ".md", table + "\n")
    return 0
