"""``focusgs data build --scenes A.usda B.usda --out DIR --split train --resolution 224x400``."""

from __future__ import annotations

import argparse
import time

from focusgs_warp.cli_types import count, size_hw
from focusgs_warp.data.build import build_dataset
from focusgs_warp.data.rig import RESOLUTIONS


def _resolution(text: str):
    """'224x400' -> the named rig size; any other 'HxW' -> (H, W) ints."""
    if text in RESOLUTIONS:
        return text
    return size_hw(text)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", nargs="+", required=True, help="USD scenes from `focusgs scenes generate`")
    parser.add_argument("--out", required=True, help="dataset root (the split goes in OUT/SPLIT/)")
    parser.add_argument("--split", required=True, choices=("train", "val", "test"))
    parser.add_argument("--resolution", default="224x400", type=_resolution,
                        help="HxW: the rig's 1600x900 calibration scaled exactly (224x400, 112x200, 56x100, ...)")
    parser.add_argument("--samples-per-scene", type=count(1), default=8, help="bins per scene (default 8)")
    parser.add_argument("--seed", type=count(0), default=0, help="placement / pseudo-depth seed (default 0)")
    parser.add_argument("--spp", type=count(1), default=4, help="RGB samples per pixel (default 4)")
    parser.add_argument("--device", default="cpu", help="ray-casting device: cpu or cuda[:N] (default cpu)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing split (default: merge the new samples into its manifest)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    manifest = build_dataset(args.scenes, args.out, split=args.split, resolution=args.resolution,
                             samples_per_scene=args.samples_per_scene, seed=args.seed, spp=args.spp,
                             device=args.device, progress=not args.no_progress, overwrite=args.overwrite)
    minutes = (time.perf_counter() - start) / 60
    count = len(args.scenes) * args.samples_per_scene
    total = len(manifest["samples"])
    print(f"wrote {count} samples to {args.out}/{args.split} ({count / minutes:.1f} samples/min); "
          f"the split now holds {total}")
    return 0
