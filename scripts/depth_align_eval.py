"""A depth-init checkpoint evaluated twice on the same test samples: its pseudo depth as given, and aligned.

    python scripts/depth_align_eval.py --checkpoint focusgs_warp/assets/demo.pt [--limit 16] [--out JSON]

``model.pixel.depth_align`` (``focusgs_warp/model/depth_align.py``) corrects each input view's pseudo-depth
scale so the views agree where they overlap. A model trained without it has never seen aligned depths, so this
is a test of the diagnosis of ``scripts/depth_scale.py`` (the model passes each view's scale error through),
not of a model trained with the option: if the views' disagreement costs the novel views, aligning the input
alone should already lift them. The same weights, samples and precision (fp32) in both runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.data.registry import open_dataset  # noqa: E402
from focusgs_warp.eval.evaluate import evaluate  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--limit", type=int, default=16, help="test samples (default 16, the online test split)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.limit < 1:
        raise ValueError(f"--limit: expected a positive count, got {a.limit}")
    model, cfg, _ = model_from_checkpoint(a.checkpoint, device=a.device)
    if not cfg.model.pixel.use_depth_init:
        raise ValueError(f"--checkpoint: expected a depth-init row (model.pixel.use_depth_init), got {cfg.row!r}")
    test = open_dataset(cfg.data, "test")
    samples = [test[i] for i in range(min(a.limit, len(test)))]
    report = {"checkpoint": a.checkpoint, "row": cfg.row, "samples": len(samples), "device": a.device}
    for align in (False, True):
        model.pixel.config = dataclasses.replace(cfg.model.pixel, depth_align=align)
        result = evaluate(model, samples, device=a.device, warmup=0).to_dict()
        per_sample = result.pop("per_sample")
        result["novel_psnr_per_sample"] = [row["novel"]["psnr"] for row in per_sample]
        report["aligned" if align else "as_given"] = result
        r = result["regions"] or {}
        print(f"depth_align={align!s:5s} PSNR all/novel/input {result['all']['psnr']:.2f} / "
              f"{result['novel']['psnr']:.2f} / {result['input']['psnr']:.2f}  SSIM novel "
              f"{result['novel']['ssim']:.3f}  inside/outside {r.get('psnr_in', float('nan')):.2f} / "
              f"{r.get('psnr_out', float('nan')):.2f}")
    gain = [y - x for x, y in zip(report["as_given"]["novel_psnr_per_sample"],
                                  report["aligned"]["novel_psnr_per_sample"])]
    report["novel_psnr_gain_per_sample"] = gain
    print(f"novel-view PSNR gain per sample: min {min(gain):+.2f}, max {max(gain):+.2f}, "
          f"{sum(g > 0 for g in gain)} of {len(gain)} samples up")
    if a.out:
        write_json(a.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
