"""``focusgs demo``: the main job on the embedded default, on CPU in a few minutes.

1. Generate a small procedural driving scene (USD) that the demo checkpoint never saw (seed 101).
2. Render one benchmark sample from it (6 surround inputs at frame 0, 18 targets) at 56x100.
3. Reconstruct it with the shipped checkpoint (``focusgs_warp/assets/demo.pt``, trained by
   ``focusgs train`` with the command recorded in ``docs/demo_checkpoint.md``).
4. Render the 12 novel views (PNGs + GIF), print PSNR / SSIM / PCC on all 18 and the novel 12, the
   Gaussian counts and the latency, and write the Gaussians to USD (G_base and G_comp as separate
   prims, with the six input cameras and, for a model with ``model.sky``, the sky as a DomeLight with its
   lat-long PNG; validated) and PLY (Gaussians only).
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from focusgs_warp.data.build import build_dataset
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.scene_gen import generate_scene
from focusgs_warp.eval.cli_render import save_views
from focusgs_warp.eval.compare import save_compare
from focusgs_warp.eval.evaluate import evaluate_sample
from focusgs_warp.io import Cameras, export_gaussians, export_ply, validate_stage
from focusgs_warp.io.usd_sky import sky_texture_path
from focusgs_warp.precision import add_precision_argument, autocast, configure, resolve_precision
from focusgs_warp.restore import default_device, model_from_checkpoint

ASSET = os.path.join(os.path.dirname(__file__), "assets", "demo.pt")
SCENE_SEED = 101


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    parser.add_argument("--checkpoint", default=ASSET, help="checkpoint (default: the shipped demo checkpoint)")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    add_precision_argument(parser)
    parser.add_argument("--seed", type=int, default=SCENE_SEED, help="scene seed (default 101, unseen in training)")


def build_sample(out: str, seed: int, resolution, device):
    """Generate scene ``seed`` and render one bin of it into ``out/data``; returns the Sample."""
    scene = generate_scene(seed, os.path.join(out, f"scene_{seed:04d}.usda"))
    root = os.path.join(out, "data")
    build_dataset([scene], root, split="test", resolution=resolution, samples_per_scene=1, seed=seed,
                  progress=False, device=device, overwrite=True)
    return scene, BenchmarkDataset(root, "test")[0]


def main(args) -> int:
    if not os.path.isfile(args.checkpoint):
        raise SystemExit(f"--checkpoint: file not found: {args.checkpoint}")
    device = torch.device(args.device) if args.device else default_device()
    precision = resolve_precision(args.precision, device, name="--precision")
    configure(precision)
    start = time.perf_counter()
    model, cfg, ckpt = model_from_checkpoint(args.checkpoint, device=device)
    height, width = _trained_resolution(ckpt)
    os.makedirs(args.out, exist_ok=True)
    print(f"[1/4] scene seed {args.seed} -> one sample at {height}x{width} ...")
    scene, sample = build_sample(args.out, args.seed, (height, width), device)
    sample = sample.to(device)
    print(f"[2/4] reconstructing with {os.path.basename(args.checkpoint)} ({cfg.row}, step {ckpt.get('step')}) ...")
    row = evaluate_sample(model, sample, precision=precision.value)
    with torch.no_grad(), autocast(device, precision):
        recon = model(sample)
    with torch.no_grad():
        novel = [i for i, n in enumerate(sample.novel) if n]
        views = sample.targets.select(novel)
        rgb = recon.render(views).rgb
    print("[3/4] novel views ->", os.path.join(args.out, "novel"), "and compare.png")
    save_views(rgb, views.names, os.path.join(args.out, "novel"))
    save_compare(recon, sample, os.path.join(args.out, "compare.png"))
    usd = export_gaussians(recon.parts(), os.path.join(args.out, "reconstruction.usdc"),
                           cameras=Cameras.from_views(sample.inputs), sky=recon.sky)
    problems = validate_stage(usd)
    ply = export_ply(recon.gaussians, os.path.join(args.out, "reconstruction.ply"))
    sky = f", its sky {sky_texture_path(usd)}" if recon.sky is not None else ""
    print(f"[4/4] wrote {usd} ({'valid' if not problems else problems}){sky} and {ply}")
    _print_metrics(row)
    print(f"done in {time.perf_counter() - start:.1f} s on {device}")
    return 0


def _trained_resolution(ckpt) -> tuple[int, int]:
    res = (ckpt.get("extra") or {}).get("resolution") or ckpt["config"].get("data", {}).get("resolution")
    return tuple(res) if res else (56, 100)


def _print_metrics(row: dict) -> None:
    def fmt(v, nd):
        return "n/a" if v is None else f"{v:.{nd}f}"

    print("| views | PSNR | SSIM | PCC |\n|---|---|---|---|")
    for name in ("all", "novel"):
        m = row[name]
        print(f"| {name} | {fmt(m['psnr'], 2)} | {fmt(m['ssim'], 3)} | {fmt(m['pcc'], 3)} |")
    c, t = row["counts"], row["latency_ms"]
    print(f"Gaussians: base {c['base']}, completion {c['completion']}, volume {c['volume']}, total {c['total']}; "
          f"reconstruction {t['reconstruction']:.0f} ms, render {t['render_per_view']:.1f} ms/view")
