"""``focusgs bench model``: per-stage latency and memory of each comparison row, per precision, batch 1.

For every row and precision: the median time of each stage (backbone, pixel branch, queries = ambiguity
mask + lifting + sampling, completion or volume branch, render of the 18 target views; each bracketed
by device synchronisation, from a separate instrumented run), the end-to-end reconstruction time and
render + total (no synchronisation inside), Gaussian counts and peak memory (CUDA:
``max_memory_allocated``; CPU: the process's peak resident set, which only grows). ``--train-step``
adds the median time of a whole training step (forward, the FocusGS loss without LPIPS, backward, AdamW)
at ``--batch`` samples, its it/s and peak memory. Warm-up runs are excluded; medians of ``--repeats``.

Inputs are random images with a layered pseudo depth and untrained weights (timing does not depend on
them); at paper scale the ResNet-50 loads random weights from a temporary file, so it has the paper's
frozen BatchNorm. Default: the paper setting (224x400) on CUDA in fp32 and bf16; on CPU the ``cpu``
presets at 112x200 in fp32. ``--set pixel.attn_scopes=[view,view,joint,joint]`` edits every row's
model config (dotted paths below ``model``), e.g. to sweep the attention scope.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import resource
import statistics
import tempfile
import time

import torch

from focusgs_warp import cli_types, paper
from focusgs_warp.bench.raster import surround_viewmats
from focusgs_warp.bench.roofline import CARDS, Counter, card_for_device, counting, summary
from focusgs_warp.bench.timing import StageTimer, synchronize, time_median_ms
from focusgs_warp.config import apply_overrides, from_dict, to_dict
from focusgs_warp.data.sample import Sample, Views
from focusgs_warp.model.decoder import render
from focusgs_warp.model.focusgs import FocusGS, FocusGSConfig
from focusgs_warp.configs import SCALES
from focusgs_warp.precision import Precision, autocast, check_precision, configure
from focusgs_warp.presets import preset, scale_resolution, scaled_queries
from focusgs_warp.report import device_name, environment, print_table, write_json
from focusgs_warp.train.losses import FocusGSLoss, LossConfig
from focusgs_warp.train.objective import Objective

DEFAULT_ROWS = "pixel_baseline,depth_init,focusgs,omni_like"
STAGES = ("backbone", "pixel", "queries", "completion", "volume", "render")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, help="cpu or cuda[:i] (default: cuda if available)")
    parser.add_argument("--rows", default=DEFAULT_ROWS, type=cli_types.rows,
                        help="comma-separated table rows (focusgs_warp/configs/row/)")
    parser.add_argument("--scale", choices=SCALES, default=None,
                        help="preset scale (default: paper on CUDA, cpu on CPU)")
    parser.add_argument("--resolution", default=None, type=cli_types.size_hw,
                        help="HxW (default: the scale's data.resolution, 224x400 for paper)")
    parser.add_argument("--precision", default=None, help="comma-separated fp32,bf16 (default: both on CUDA, fp32 on CPU)")
    parser.add_argument("--repeats", type=cli_types.count(1), default=None, help="timed runs per row (default 10 GPU, 2 CPU)")
    parser.add_argument("--warmup", type=cli_types.count(0), default=2, help="untimed runs first (compiles, allocator)")
    parser.add_argument("--train-step", action="store_true", help="also time a training step at --batch samples")
    parser.add_argument("--batch", type=cli_types.count(1), default=2, help="samples per training step (--train-step)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        help="model config override KEY=VALUE below model (repeatable)")
    parser.add_argument("--floor", default=None, choices=["auto", *sorted(CARDS)],
                        help="also count each stage's operator-level floor on this card (focusgs_warp.bench.roofline; "
                             "auto: the CUDA device's own) from one extra untimed run, beside the measured medians")
    parser.add_argument("--tag", default="", help="label written into every row (e.g. the override set)")
    parser.add_argument("--out", default="bench_results/model.json", help="JSON output path")


def synthetic_sample(height: int, width: int, *, device, seed: int = 0):
    """Six surround inputs and 18 targets (3 frames) with random images and a layered pseudo depth."""
    g = torch.Generator().manual_seed(seed)
    f = 0.79 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    depth = 5.0 + 30.0 * torch.rand(6, 1, 1, generator=g) * torch.ones(6, height, width)
    depth[:, :, width // 3: width // 2] = 4.0
    inputs = Views(images=torch.rand(6, height, width, 3, generator=g), Ks=K.repeat(6, 1, 1),
                   viewmats=surround_viewmats(6, dtype=torch.float32, device="cpu"))
    targets = Views(images=torch.rand(18, height, width, 3, generator=g), Ks=K.repeat(18, 1, 1),
                    viewmats=surround_viewmats(18, dtype=torch.float32, device="cpu"))
    return Sample(key=f"bench{seed}", inputs=inputs, targets=targets, pseudo_depth=depth,
                  pseudo_conf=torch.ones_like(depth), novel=[True] * 12 + [False] * 6).to(device)


def _peak_memory_mb(device) -> float:
    if torch.device(device).type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def model_config(row: str, scale: str, height: int, width: int, overrides, weights_dir: str):
    """The row's preset at ``height x width`` with ``overrides``; paper trunks get random weights from a file."""

    import torchvision

    cfg = preset(row, scale=scale, n_queries=scaled_queries(paper.N_QUERIES, height, width))
    if overrides:
        cfg = from_dict(FocusGSConfig, apply_overrides(to_dict(cfg), overrides), path="model")
    bb = cfg.backbone
    if bb.weights_path is None and not bb.allow_random_init:
        path = os.path.join(weights_dir, f"{bb.name}_random.pth")
        if not os.path.exists(path):
            torch.save(getattr(torchvision.models, bb.name)(weights=None).state_dict(), path)
        cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(bb, weights_path=path))
    return cfg


def _infer_once(model, sample, precision, stage=None):
    with torch.no_grad(), autocast(sample.inputs.images.device, precision):
        recon = model(sample, stage=stage)
        ctx = stage("render") if stage is not None else contextlib.nullcontext()
        with ctx:
            recon.render(sample.targets)
    return recon


def bench_inference(model, sample, precision: str, device, warmup: int, repeats: int) -> dict:
    timer = StageTimer(device)
    recon = timer.run(lambda t: _infer_once(model, sample, precision, t), warmup=warmup, repeats=repeats)

    def reconstruct():
        with torch.no_grad(), autocast(device, precision):
            return model(sample)

    g = recon.gaussians
    # The end-to-end timers, each after its own warm-up; their min and max go to the JSON beside the medians (on a
    # noisy GPU host, 2026-12-25, these medians scattered 52-85 ms across runs while the stage medians agreed).
    warm = max(1, warmup)
    ends = {"reconstruction": time_median_ms(reconstruct, device=device, warmup=warm, repeats=repeats),
            "render_18": time_median_ms(lambda: render(g, sample.targets, sky=recon.sky), device=device, warmup=warm,
                                        repeats=repeats),
            "total": time_median_ms(lambda: _infer_once(model, sample, precision), device=device, warmup=warm,
                                    repeats=repeats)}
    counts = recon.counts()
    spread = {f"{name}_{k}_ms": t[f"{k}_ms"] for name, t in ends.items() for k in ("min", "max")}
    return dict(stages=timer.medians(), **{f"{name}_ms": t["median_ms"] for name, t in ends.items()}, **spread,
                gaussians=counts["total"], base=counts["base"], extra=counts["completion"] + counts["volume"])


def floor_stages(model, sample, precision: str, card: str) -> dict:
    """Each stage's operator-level floor on ``card`` [ms] (focusgs_warp.bench.roofline), from one untimed run."""
    counter = Counter(CARDS[card], tf32=check_precision(precision) is Precision.BF16)
    with counting(counter), counter:
        _infer_once(model, sample, precision, counter.at)
    return {stage: entry["roofline"]["ms"] for stage, entry in summary(counter).items() if stage in STAGES}


def bench_train_step(model, samples, precision: str, device, warmup: int, repeats: int) -> dict:
    model.train()
    objective = Objective(FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)).to(device))
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, note = [], None
    try:
        for i in range(warmup + repeats):
            synchronize(device)
            start = time.perf_counter()
            with autocast(device, precision):
                loss = sum(objective(model, s)[0] for s in samples) / len(samples)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            synchronize(device)
            if i >= warmup:
                times.append((time.perf_counter() - start) * 1e3)
    except torch.OutOfMemoryError:  # reported as a result: the configuration does not fit this device
        note, loss = "out of memory", None  # drop the failed step's graph
        opt.zero_grad(set_to_none=True)
    finally:
        model.eval()
    out = dict(train_step_ms=None, train_it_per_s=None, train_peak_memory_mb=_peak_memory_mb(device))
    if note is not None:
        return dict(out, train_note=note)
    step = statistics.median(times)
    return dict(out, train_step_ms=step, train_it_per_s=1e3 / step)


def bench_row(row: str, precision: str, args, *, scale, height, width, device, repeats, weights_dir,
              floor: str | None = None) -> dict:
    torch.manual_seed(0)
    cfg = model_config(row, scale, height, width, args.overrides, weights_dir)
    model = FocusGS(cfg).to(device).eval()
    sample = synthetic_sample(height, width, device=device)
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    out = dict(row=row, precision=precision, tag=args.tag)
    out.update(bench_inference(model, sample, precision, device, args.warmup, repeats))
    out["peak_memory_mb"] = _peak_memory_mb(device)
    if floor:
        out["floor_card"] = floor
        for name, ms in floor_stages(model, sample, precision, floor).items():
            out[f"{name}_floor_ms"] = ms
    if args.train_step:
        samples = [synthetic_sample(height, width, device=device, seed=s) for s in range(args.batch)]
        out.update(bench_train_step(model, samples, precision, device, args.warmup + 1, repeats))
    for name in STAGES:
        out[f"{name}_ms"] = out["stages"].get(name)
    del model
    if torch.device(device).type == "cuda":
        torch.cuda.empty_cache()
    return out


def _parse(args):
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device: cuda requested but CUDA is not available (use --device cpu)")
    on_gpu = device.type == "cuda"
    scale = args.scale or ("paper" if on_gpu else "cpu")
    height, width = args.resolution or scale_resolution(scale)
    precisions = [check_precision(p.strip(), name="--precision").value
                  for p in (args.precision or ("fp32,bf16" if on_gpu else "fp32")).split(",") if p.strip()]
    repeats = args.repeats or (10 if on_gpu else 2)
    floor = args.floor
    if floor == "auto":
        try:
            floor = card_for_device(device)  # before any row runs
        except ValueError as e:
            raise SystemExit(str(e)) from None
    return device, scale, height, width, precisions, repeats, floor


def main(args) -> int:
    device, scale, height, width, precisions, repeats, floor = _parse(args)
    rows = []
    with tempfile.TemporaryDirectory() as weights_dir:
        for precision in precisions:
            configure(precision)
            for row in (r.strip() for r in args.rows.split(",") if r.strip()):
                rows.append(bench_row(row, precision, args, scale=scale, height=height, width=width, device=device,
                                      repeats=repeats, weights_dir=weights_dir, floor=floor))
    print(f"focusgs bench model on {device_name(device)}; {scale} presets at {height}x{width}, batch 1, untrained "
          f"weights, medians of {repeats} runs after {args.warmup} warm-up; render = 18 target views; stages "
          f"synchronised separately" + (f"; overrides {args.overrides}" if args.overrides else ""))
    cols = ["row", "precision", "gaussians", *[f"{s}_ms" for s in STAGES], "reconstruction_ms", "render_18_ms",
            "total_ms", "peak_memory_mb"]
    if args.train_step:
        cols += ["train_step_ms", "train_it_per_s", "train_peak_memory_mb"]
    print_table(rows, cols)
    if floor:
        print(f"\noperator-level floors [ms] on {floor} (one kernel per operator at the card's peak "
              "rates; focusgs_warp/bench/roofline.py), beside the medians above:")
        print_table(rows, ["row", "precision", *[f"{s}_floor_ms" for s in STAGES]])
    write_json(args.out, {"benchmark": "model", "device": device_name(device), "scale": scale,
                          "resolution": [height, width], "overrides": args.overrides, "train_batch": args.batch,
                          "environment": environment(), "rows": rows})
    return 0
