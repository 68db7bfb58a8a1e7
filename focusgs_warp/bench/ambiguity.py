"""``focusgs bench ambiguity``: ambiguity mask + ray-segment lifting + query sampling.

Default problem: 6 surround views of 224 x 400, N_q = 60,000 (the paper's nuScenes setting), on synthetic
depth maps (ground plane, far background and random boxes, so the mask has real discontinuities). The same
full sizes run on the CPU (the stages are cheap); pass smaller ``--height/--width`` to scale down.
"""

from __future__ import annotations

import argparse
import math

import torch

from focusgs_warp import paper
from focusgs_warp.bench.timing import time_median_ms
from focusgs_warp.ops.ambiguity import ambiguity_mask
from focusgs_warp.ops.lifting import lift_segments
from focusgs_warp.ops.sampling import sample_queries
from focusgs_warp.report import device_name, environment, print_table, write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Benchmark flags (cheap: no heavy imports)."""
    parser.add_argument("--device", default="cuda", help="cpu or cuda (default cuda; falls back with an error)")
    parser.add_argument("--views", type=int, default=paper.NUM_VIEWS)
    parser.add_argument("--height", type=int, default=paper.RESOLUTION[0])
    parser.add_argument("--width", type=int, default=paper.RESOLUTION[1])
    parser.add_argument("--queries", type=int, default=paper.N_QUERIES)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench_results/ambiguity.json")


def synthetic_scene(views: int, height: int, width: int, *, seed: int = 0):
    """``(depth [V,H,W], Ks [V,3,3], viewmats [V,4,4])`` on the CPU: a 1.5 m high camera ring looking out
    (yaw 360/V apart) over a ground plane, a 120 m background and 12 boxes per view at 4-40 m."""
    g = torch.Generator().manual_seed(seed)
    fx = 0.55 * width
    Ks = torch.tensor([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]]).repeat(views, 1, 1)
    rows = torch.arange(height, dtype=torch.float32)[:, None] + 0.5 - height / 2
    ground = torch.where(rows > 0, 1.5 * fx / rows.clamp_min(1e-3), torch.full_like(rows, 120.0))
    depth = ground.clamp_max(120.0).expand(views, height, width).clone()
    for v in range(views):
        for _ in range(12):
            h = int(torch.randint(height // 10, height // 2, (1,), generator=g))
            w = int(torch.randint(width // 20, width // 4, (1,), generator=g))
            y0 = int(torch.randint(height // 3, height - h // 2, (1,), generator=g))
            x0 = int(torch.randint(0, width - w, (1,), generator=g))
            z = float(torch.rand(1, generator=g)) * 36.0 + 4.0
            patch = depth[v, max(y0 - h, 0):y0, x0:x0 + w]
            patch.copy_(torch.minimum(patch, torch.full_like(patch, z)))
    viewmats = torch.eye(4).repeat(views, 1, 1)
    for v in range(views):
        yaw = 2 * math.pi * v / views
        forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
        down = torch.tensor([0.0, 0.0, -1.0])
        rot = torch.stack([right, down, forward])          # rows: camera x, y, z axes in world (z up)
        centre = torch.tensor([0.0, 0.0, 1.5])
        viewmats[v, :3, :3] = rot
        viewmats[v, :3, 3] = -rot @ centre
    return depth, Ks, viewmats


def main(args: argparse.Namespace) -> int:
    """Time each stage and the whole chain; print a table and write JSON."""
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda requested but CUDA is not available (use --device cpu)")
        return 2
    depth, Ks, viewmats = (x.to(device) for x in synthetic_scene(args.views, args.height, args.width,
                                                                 seed=args.seed))
    mask = ambiguity_mask(depth).mask
    segments = lift_segments(depth, mask, Ks, viewmats)

    def chain():
        m = ambiguity_mask(depth).mask
        s = lift_segments(depth, m, Ks, viewmats)
        return sample_queries(s, args.queries, generator=torch.Generator().manual_seed(args.seed))

    stages = {
        "ambiguity_mask": lambda: ambiguity_mask(depth),
        "lift_segments": lambda: lift_segments(depth, mask, Ks, viewmats),
        "sample_queries": lambda: sample_queries(segments, args.queries,
                                                 generator=torch.Generator().manual_seed(args.seed)),
        "total (mask+lift+sample)": chain,
    }
    name = device_name(device)
    shape = f"{args.views}x{args.height}x{args.width}"
    rows = []
    for stage, fn in stages.items():
        timing = time_median_ms(fn, device=device, warmup=args.warmup, repeats=args.repeats)
        rows.append({"stage": stage, "device": name, "shape": shape, "queries": args.queries,
                     "mask_density": float(mask.float().mean()), "segments": segments.count, **timing})
    full = (args.views, args.height, args.width, args.queries) == (paper.NUM_VIEWS, *paper.RESOLUTION, paper.N_QUERIES)
    print(f"ambiguity bench on {name}: {shape}, N_q={args.queries}"
          + ("" if full else " (scaled-down sizes)") + f", median of {args.repeats} runs")
    print_table(rows, ["stage", "device", "shape", "queries", "mask_density", "segments", "median_ms",
                       "min_ms", "max_ms"])
    write_json(args.out, {"benchmark": "ambiguity", "rows": rows, "environment": environment(),
                          "args": vars(args)})
    return 0
