"""``focusgs render --checkpoint CKPT --out DIR``: novel views of one sample as PNGs and a GIF."""

from __future__ import annotations

import argparse
import io
import os

import numpy as np
import torch

from focusgs_warp.atomic import write_bytes_atomic, write_png_atomic
from focusgs_warp.cli_types import count
from focusgs_warp.data.registry import at_root, open_dataset
from focusgs_warp.errors import UserError
from focusgs_warp.restore import default_device, model_from_checkpoint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a checkpoint written by focusgs train")
    parser.add_argument("--data", default=None, help="dataset root (default: the run config's data.root)")
    parser.add_argument("--split", default=None, help="split (default: data.eval_split)")
    parser.add_argument("--index", type=count(0), default=0, help="sample index in the split (0-based)")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    parser.add_argument("--out", required=True, help="output folder")


def save_views(rgb, names, folder: str) -> list[str]:
    """Write [V, H, W, 3] images in [0, 1] as PNGs (atomically) and a GIF of them; returns the paths."""
    from PIL import Image

    os.makedirs(folder, exist_ok=True)
    frames, paths = [], []
    for img, name in zip(rgb, names):
        arr = (img.detach().clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
        path = os.path.join(folder, f"{name.replace('@', '_')}.png")
        write_png_atomic(path, arr)
        frames.append(Image.fromarray(arr))
        paths.append(path)
    if frames:
        buf = io.BytesIO()
        frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=300, loop=0)
        paths.append(write_bytes_atomic(os.path.join(folder, "views.gif"), buf.getvalue()))
    return paths


def main(args) -> int:
    device = torch.device(args.device) if args.device else default_device()
    model, cfg, _ = model_from_checkpoint(args.checkpoint, device=device)
    data = at_root(cfg.data, args.data) if args.data else cfg.data
    split = args.split or data.eval_split
    dataset = open_dataset(data, split)
    if args.index >= len(dataset):
        raise UserError(f"--index: expected an int in [0, {len(dataset)}) (the samples of split {split!r}), "
                        f"got {args.index}")
    sample = dataset[args.index].to(device)
    with torch.no_grad():
        recon = model(sample)
        novel = [i for i, n in enumerate(sample.novel) if n] or list(range(sample.targets.count))
        views = sample.targets.select(novel)
        out = recon.render(views)
    names = views.names or [f"view{i:02d}" for i in range(views.count)]
    for p in save_views(out.rgb, names, args.out):
        print(p)
    return 0
