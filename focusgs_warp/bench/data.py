"""``focusgs bench data``: bins per second of the online data kind (``focusgs_warp.data.online``).

For each resolution: the streets are generated (missing ones only, in parallel) and loaded onto the device
once (reported, not part of the rates), then the median over ``--repeats`` runs after ``--warmup`` runs of

- ``raycast``: place a bin, re-pose the moving cars and refit the BVH for each of its 3 frames, ray-cast the
  18 views (RGB with ``--spp`` samples per pixel + centre-ray depth), gather them in target order;
- ``pseudo_depth``: the seeded pseudo metric depth + confidence of the 6 inputs, the disparity of the 18
  targets and its PCC reference, on one bin's GT depth;
- ``total``: ``dataset[i]``, the whole Sample (both of the above plus the disk format's rounding).

Each run uses the next bin index (so the streets and positions vary); timers synchronise the device.
"""

from __future__ import annotations

import argparse
import time

import torch

from focusgs_warp.bench.timing import synchronize, time_median_ms
from focusgs_warp.data.online import OnlineStreets, parse_resolution
from focusgs_warp.data.online_scenes import generate_scenes, split_scene_seeds
from focusgs_warp.report import device_name, environment, print_table, write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cuda", help="cpu or cuda[:i] (default cuda)")
    parser.add_argument("--resolution", nargs="+", default=["112x200", "224x400"],
                        help="HxW sizes (default 112x200 224x400)")
    parser.add_argument("--scenes", type=int, default=4, help="train-split streets to load (default 4)")
    parser.add_argument("--scene-dir", default="data/online_scenes/train", help="where the streets are generated")
    parser.add_argument("--workers", type=int, default=None, help="scene-generation processes (default: all cores)")
    parser.add_argument("--spp", type=int, default=4, help="RGB samples per pixel (default 4)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench_results/data.json")


def _stage_timings(ds, *, device, warmup: int, repeats: int) -> dict[str, dict]:
    counter = iter(range(10**9))
    depth = ds.raycast(ds.bin(0))["depth"]
    stages = {
        "raycast": lambda: ds.raycast(ds.bin(next(counter) % len(ds))),
        "pseudo_depth": lambda: ds.pseudo_depths(depth, next(counter)),
        "total": lambda: ds[next(counter) % len(ds)],
    }
    return {name: time_median_ms(fn, device=device, warmup=warmup, repeats=repeats) for name, fn in stages.items()}


def main(args: argparse.Namespace) -> int:
    """Time each stage at each resolution; print a table and write JSON."""
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda requested but CUDA is not available (use --device cpu)")
        return 2
    for name in ("warmup", "repeats", "scenes", "spp"):
        if getattr(args, name) < (0 if name == "warmup" else 1):
            print(f"error: --{name} must be {'>= 0' if name == 'warmup' else '>= 1'}, got {getattr(args, name)}")
            return 2
    try:
        sizes = [parse_resolution(r) for r in args.resolution]
    except ValueError as exc:
        print(f"error: --{exc}")
        return 2
    tic = time.perf_counter()
    paths = generate_scenes(split_scene_seeds("train", args.scenes), args.scene_dir, workers=args.workers)
    generate_s = time.perf_counter() - tic
    name, rows = device_name(device), []
    for h, w in sizes:
        synchronize(device)
        tic = time.perf_counter()
        ds = OnlineStreets(paths, resolution=(h, w), length=10**6, seed=args.seed, spp=args.spp, device=device)
        synchronize(device)
        load_s = time.perf_counter() - tic
        for stage, timing in _stage_timings(ds, device=device, warmup=args.warmup, repeats=args.repeats).items():
            rows.append({"resolution": f"{h}x{w}", "stage": stage, "device": name, "spp": args.spp,
                         "streets": len(paths), "load_s": load_s, **timing,
                         "bins_per_s": 1e3 / timing["median_ms"] if stage == "total" else None})
    print(f"data bench on {name}: {len(paths)} streets (generated/checked in {generate_s:.1f} s), spp {args.spp}, "
          f"median of {args.repeats} runs after {args.warmup} warm-up")
    print_table(rows, ["resolution", "stage", "device", "median_ms", "min_ms", "max_ms", "bins_per_s", "load_s"])
    write_json(args.out, {"benchmark": "data", "rows": rows, "generate_s": generate_s, "environment": environment(),
                          "args": vars(args)})
    return 0
