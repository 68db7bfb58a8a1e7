"""What a row's disocclusion holes cost: its novel views with the holes filled from another row's renders.

    python scripts/fill_holes.py --holes RUN_B/checkpoints/step_00000800.pt --filler RUN_A/checkpoints/step_00000800.pt
        [--samples 16] [--out JSON]

Rows that place G_base at the (pseudo) depth, (b) and (d), render sharp depth edges, and in novel views the
background they disocclude shows black: no Gaussian covers it (``focusgs eval``'s ``coverage``: pixels of rendered
alpha below 0.5). The pixel baseline's blurrier depth smears Gaussians over those places instead. This script
renders the test split with both checkpoints and scores, per novel image as ``focusgs eval`` does (PSNR per image,
mean over a sample's views, then over samples): the ``--holes`` row, the ``--filler`` row, and the ``--holes``
row with its hole pixels replaced by the filler's render. The last is what filling the holes as well as the
filler does would give, everything else kept: the share of the gap that the holes explain. Both checkpoints
must have been trained on the same data (the test split is the ``--holes`` run's). Also the share of the hole
pixels that lie inside the eval's ambiguity regions (the targets' ground-truth-depth manifold under the
``--holes`` row's query rule), where completion is meant to act.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.data.registry import open_dataset  # noqa: E402
from focusgs_warp.eval import metrics  # noqa: E402
from focusgs_warp.eval.evaluate import HOLE_ALPHA  # noqa: E402
from focusgs_warp.model.query_sources import liftable_manifold  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402


def filled(pred: torch.Tensor, alpha: torch.Tensor, filler: torch.Tensor) -> torch.Tensor:
    """``pred`` [..., H, W, 3] with its holes (``alpha`` [..., H, W] below HOLE_ALPHA) taken from ``filler``."""
    if pred.shape != filler.shape or pred.shape[:-1] != alpha.shape:
        raise ValueError(f"pred, alpha, filler: expected [..., H, W, 3], [..., H, W], [..., H, W, 3], got "
                         f"{tuple(pred.shape)}, {tuple(alpha.shape)}, {tuple(filler.shape)}")
    return torch.where((alpha < HOLE_ALPHA)[..., None], filler, pred)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--holes", required=True, help="checkpoint of the row whose holes are filled")
    p.add_argument("--filler", required=True, help="checkpoint of the row whose renders fill them")
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.samples < 1:
        raise ValueError(f"--samples: expected a positive count, got {a.samples}")
    model_h, cfg, ckpt_h = model_from_checkpoint(a.holes, device=a.device)
    model_f, cfg_f, ckpt_f = model_from_checkpoint(a.filler, device=a.device)
    test = open_dataset(cfg.data, "test")
    n = min(a.samples, len(test))
    scores = {"holes_row": [], "filler_row": [], "holes_filled": []}
    hole_fraction, holes, holes_in_regions = [], 0, 0
    for i in range(n):
        sample = test[i].to(a.device)
        novel = [j for j, flag in enumerate(sample.novel or []) if flag]
        if not novel:
            raise ValueError(f"test sample {i}: no novel target views to score")
        with torch.no_grad():
            out_h = model_h(sample).render(sample.targets)
            out_f = model_f(sample).render(sample.targets)
        gt = sample.targets.images[novel]
        pred_h, pred_f = out_h.rgb.clamp(0, 1)[novel], out_f.rgb.clamp(0, 1)[novel]
        for key, pred in (("holes_row", pred_h), ("filler_row", pred_f),
                          ("holes_filled", filled(pred_h, out_h.alpha[novel], pred_f))):
            scores[key].append(float(metrics.psnr(pred, gt).mean()))
        hole = out_h.alpha[novel] < HOLE_ALPHA
        hole_fraction.append(float(hole.float().mean()))
        if sample.targets.depths is not None:
            region = liftable_manifold(sample.targets.depths, cfg.model.ambiguity)[novel]
            holes, holes_in_regions = holes + int(hole.sum()), holes_in_regions + int((hole & region).sum())
    result = {"holes": a.holes, "holes_row": cfg.row, "holes_step": ckpt_h.get("step"),
              "filler": a.filler, "filler_row": cfg_f.row, "filler_step": ckpt_f.get("step"), "samples": n,
              "hole_alpha": HOLE_ALPHA, "hole_fraction_novel": statistics.fmean(hole_fraction),
              "holes_inside_regions": holes_in_regions / holes if holes else None,
              "novel_psnr": {k: statistics.fmean(v) for k, v in scores.items()}}
    s = result["novel_psnr"]
    print(f"{n} test samples, novel views: {cfg.row} {s['holes_row']:.2f} dB (holes: "
          f"{100 * result['hole_fraction_novel']:.1f} % of the pixels), {cfg_f.row} {s['filler_row']:.2f}, "
          f"{cfg.row} with its holes filled from {cfg_f.row} {s['holes_filled']:.2f}")
    if result["holes_inside_regions"] is not None:
        print(f"{100 * result['holes_inside_regions']:.1f} % of the hole pixels lie inside the ambiguity regions")
    if a.out:
        write_json(a.out, result, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
