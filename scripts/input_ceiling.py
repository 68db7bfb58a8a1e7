"""What pixel-aligned Gaussians can reach on a bin when nothing has to be predicted (issue "A trained FocusGS", item 4).

    python scripts/input_ceiling.py --data data/demo --split test [--bins 0 1] [--steps 300] [--out JSON]

One Gaussian per input pixel at its ground-truth depth (sky at ``--sky-depth``), coloured by the pixel, isotropic
with a std-dev of ``--footprint`` pixels at its depth, opacity 0.99 (alpha's cap): the representation the pixel
branch predicts, with a perfect depth and a perfect colour. Three numbers per bin, on the 6 input and 12 novel
target views, rendered with the project's rasterizer:

- ``init``: as placed, nothing fitted.
- ``fit_inputs``: colours, log-scales and opacity logits fitted by Adam (L1) to the 6 input views only; its
  input-view PSNR is the ceiling a feed-forward model can reach there at this resolution, and its novel-view
  PSNR what a perfect pixel-only reconstruction of the inputs gives elsewhere.
- ``fit_all``: the same fitted to all 18 targets: the best the pixel-aligned Gaussians (with fixed centres) can do
  on the novel views; what stays missing there is what they cannot cover (disocclusions, out-of-view areas):
  the part completion is for.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.data.dataset import BenchmarkDataset  # noqa: E402
from focusgs_warp.eval.metrics import psnr  # noqa: E402
from focusgs_warp.geometry import pixel_rays  # noqa: E402
from focusgs_warp.ops.rasterize import rasterize  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402

ALPHA_CAP = 0.99


def pixel_gaussians(views, sky_depth: float, footprint: float) -> dict[str, torch.Tensor]:
    """One Gaussian per pixel of ``views`` at its depth (0 = sky -> ``sky_depth``), coloured by the pixel."""
    v, h, w = views.count, views.height, views.width
    depth = torch.where(views.depths > 0, views.depths, torch.full_like(views.depths, sky_depth))  # [V, H, W]
    origins, dirs = pixel_rays(views.Ks, views.viewmats, h, w)  # dirs with unit camera z: origin + d dir at depth d
    means = (origins + depth[..., None] * dirs).reshape(-1, 3)
    scales = (footprint * depth / views.Ks[:, 0, 0, None, None]).reshape(-1, 1).expand(-1, 3)
    n = v * h * w
    return {
        "means": means,
        "log_scales": scales.log(),
        "opacity_logits": torch.full((n,), torch.logit(torch.tensor(ALPHA_CAP)).item()),
        "color_logits": torch.logit(views.images.reshape(-1, 3).clamp(1e-3, 1 - 1e-3)),
    }


def render(g: dict[str, torch.Tensor], views):
    n = g["means"].shape[0]
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    out = rasterize(g["means"], quats, g["log_scales"].exp(), torch.sigmoid(g["opacity_logits"]),
                    torch.sigmoid(g["color_logits"]), views.viewmats, views.Ks, views.width, views.height)
    return out.rgb


def scores(g, sample) -> dict[str, float]:
    with torch.no_grad():
        p = psnr(render(g, sample.targets), sample.targets.images)
    novel = torch.tensor(sample.novel)
    return {"input": p[~novel].mean().item(), "novel": p[novel].mean().item()}


def fit(g0, sample, *, on_inputs_only: bool, steps: int, lr: float) -> dict[str, torch.Tensor]:
    g = {k: v.clone().requires_grad_(k != "means") for k, v in g0.items()}
    views = sample.inputs if on_inputs_only else sample.targets
    opt = torch.optim.Adam([g["log_scales"], g["opacity_logits"], g["color_logits"]], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        loss = (render(g, views) - views.images).abs().mean()
        loss.backward()
        opt.step()
    return {k: v.detach() for k, v in g.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a built data folder (focusgs data build)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--bins", type=int, nargs="*", help="bin indices (default: all)")
    ap.add_argument("--steps", type=int, default=300, help="Adam steps per fit")
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--sky-depth", type=float, default=200.0, help="depth [m] given to sky pixels (depth 0)")
    ap.add_argument("--footprint", type=float, default=0.7, help="initial std-dev in pixels at the Gaussian's depth")
    ap.add_argument("--out", help="write the per-bin numbers as JSON here")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    ds = BenchmarkDataset(args.data, args.split)
    bins = range(len(ds)) if not args.bins else args.bins
    rows = []
    for i in bins:
        sample = ds[i]
        g = pixel_gaussians(sample.inputs, args.sky_depth, args.footprint)
        row = {"bin": sample.key, "init": scores(g, sample)}
        for name, only in (("fit_inputs", True), ("fit_all", False)):
            row[name] = scores(fit(g, sample, on_inputs_only=only, steps=args.steps, lr=args.lr), sample)
        rows.append(row)
        print(f"{sample.key}: " + "  ".join(f"{k} {row[k]['input']:.2f}/{row[k]['novel']:.2f}"
                                            for k in ("init", "fit_inputs", "fit_all")) + "  (input/novel dB)",
              flush=True)
    mean = {k: {s: sum(r[k][s] for r in rows) / len(rows) for s in ("input", "novel")}
            for k in ("init", "fit_inputs", "fit_all")}
    print("mean: " + "  ".join(f"{k} {mean[k]['input']:.2f}/{mean[k]['novel']:.2f}" for k in mean))
    if args.out:
        write_json(args.out, {"args": vars(args), "bins": rows, "mean": mean}, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
