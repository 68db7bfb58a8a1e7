"""``focusgs bench model``: latency and memory of each comparison row, batch 1.

For every row: reconstruction time (backbone -> all Gaussians), render time per view over the 18
target views, total, Gaussian counts and peak memory (CUDA: ``max_memory_allocated``; CPU: the
process's peak resident set, which only grows, so CPU rows are reported in run order). Inputs are
random images with a synthetic pseudo depth at the chosen resolution and untrained weights: timing
does not depend on the weights. Default: the paper setting (224x400, ResNet-50) on CUDA; on CPU the
``cpu`` presets at 112x200 unless ``--scale paper`` is given.
"""

from __future__ import annotations

import argparse

from focusgs_warp import cli_types

DEFAULT_ROWS = "pixel_baseline,depth_init,focusgs,omni_like"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, help="cpu or cuda[:i] (default: cuda if available)")
    parser.add_argument("--rows", default=DEFAULT_ROWS, type=cli_types.rows,
                        help="comma-separated rows of focusgs_warp.model.presets")
    parser.add_argument("--scale", choices=("paper", "cpu"), default=None, help="preset scale (default: paper on CUDA, cpu on CPU)")
    parser.add_argument("--resolution", default=None, type=cli_types.size_hw,
                        help="HxW (default 224x400 for paper, 112x200 for cpu)")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per row (default 10 GPU, 2 CPU)")
    parser.add_argument("--out", default="bench_results/model.json", help="JSON output path")


def synthetic_sample(height: int, width: int, *, device, seed: int = 0):
    """Six surround inputs and 18 targets (3 frames) with random images and a layered pseudo depth."""
    import torch

    from focusgs_warp.bench.raster import surround_viewmats
    from focusgs_warp.data.sample import Sample, Views

    g = torch.Generator().manual_seed(seed)
    f = 0.79 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    depth = 5.0 + 30.0 * torch.rand(6, 1, 1, generator=g) * torch.ones(6, height, width)
    depth[:, :, width // 3: width // 2] = 4.0
    inputs = Views(images=torch.rand(6, height, width, 3, generator=g), Ks=K.repeat(6, 1, 1),
                   viewmats=surround_viewmats(6, dtype=torch.float32, device="cpu"))
    targets = Views(images=torch.rand(18, height, width, 3, generator=g), Ks=K.repeat(18, 1, 1),
                    viewmats=surround_viewmats(18, dtype=torch.float32, device="cpu"))
    return Sample(key="bench", inputs=inputs, targets=targets, pseudo_depth=depth, pseudo_conf=torch.ones_like(depth),
                  novel=[True] * 12 + [False] * 6).to(device)


def _peak_memory_mb(device) -> float:
    import resource

    import torch

    if torch.device(device).type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_row(row: str, scale: str, height: int, width: int, device, repeats: int) -> dict:
    import statistics

    import torch

    from focusgs_warp.eval.evaluate import evaluate_sample
    from focusgs_warp.model.focusgs import FocusGS
    from focusgs_warp.model.presets import preset, scaled_queries

    n_q = scaled_queries(60_000, height, width)
    cfg = preset(row, scale=scale, n_queries=n_q)
    model = FocusGS(cfg).to(device).eval()
    sample = synthetic_sample(height, width, device=device)
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    runs = [evaluate_sample(model, sample, score_mask=False) for _ in range(repeats + 1)][1:]  # first run warms up / compiles
    lat = {k: statistics.median(r["latency_ms"][k] for r in runs) for k in runs[0]["latency_ms"]}
    counts = runs[0]["counts"]
    del model
    return dict(row=row, gaussians=counts["total"], base=counts["base"], extra=counts["completion"] + counts["volume"],
                reconstruction_ms=lat["reconstruction"], render_per_view_ms=lat["render_per_view"],
                total_ms=lat["total"], peak_memory_mb=_peak_memory_mb(device))


def main(args) -> int:
    import torch

    from focusgs_warp.bench.common import device_name, environment, print_table, write_json

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    on_gpu = device.type == "cuda"
    scale = args.scale or ("paper" if on_gpu else "cpu")
    height, width = args.resolution or ((224, 400) if scale == "paper" else (112, 200))
    repeats = args.repeats or (10 if on_gpu else 2)
    rows = [bench_row(r.strip(), scale, height, width, device, repeats) for r in args.rows.split(",") if r.strip()]
    print(f"focusgs bench model on {device_name(device)}; {scale} presets at {height}x{width}, batch 1, "
          f"untrained weights, medians of {repeats} runs; render = 18 target views")
    print_table(rows, ["row", "gaussians", "base", "extra", "reconstruction_ms", "render_per_view_ms", "total_ms",
                       "peak_memory_mb"])
    write_json(args.out, {"benchmark": "model", "device": device_name(device), "scale": scale,
                          "resolution": [height, width], "environment": environment(), "rows": rows})
    return 0
