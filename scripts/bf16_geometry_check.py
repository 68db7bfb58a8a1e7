"""How much the camera geometry's precision under bf16 autocast moves a trained model's renders.

Renders one sample three ways with the same weights and the same seed of the query draw (each run draws from its
own mask, so bf16's anchors can differ from fp32's: ``scripts/bf16_agreement.py`` compares on shared anchors):
fp32; bf16 autocast as the code runs now (camera geometry in full precision, ``geometry.full_precision``); and
bf16 with the geometry as it ran before that fix (the undecorated functions, ``__wrapped__``, patched back in:
the deformable attention's key points and projections then run as bf16 matmuls). Prints PSNR of each bf16
render against the fp32 one and against the ground truth (novel views). CPU is enough (bf16 autocast runs there too)::

    focusgs demo --device cpu --out /tmp/demo      # the demo checkpoint's scene, seed 101
    python scripts/bf16_geometry_check.py --data /tmp/demo/data --out docs/results/bf16_geometry_check.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from focusgs_warp import geometry  # noqa: E402
from focusgs_warp.data.dataset import BenchmarkDataset  # noqa: E402
from focusgs_warp.demo import ASSET  # noqa: E402
from focusgs_warp.eval.metrics import psnr  # noqa: E402
from focusgs_warp.model import deformable_attention as da  # noqa: E402
from focusgs_warp.precision import autocast  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402


@contextlib.contextmanager
def old_geometry():
    """The deformable attention's key points and projection without full_precision (as before the fix)."""
    saved = da.project_points, da.gaussian_key_points
    da.project_points, da.gaussian_key_points = geometry.project_points.__wrapped__, da.gaussian_key_points.__wrapped__
    try:
        yield
    finally:
        da.project_points, da.gaussian_key_points = saved


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=ASSET)
    p.add_argument("--data", required=True, help="a dataset root with a test split (focusgs demo writes one)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    model, _, _ = model_from_checkpoint(a.checkpoint, device=a.device)
    model.eval()
    sample = BenchmarkDataset(a.data, "test")[0].to(a.device)
    novel = torch.tensor(sample.novel, device=a.device)
    renders = {}
    for name, precision, ctx in (("fp32", "fp32", contextlib.nullcontext), ("bf16", "bf16", contextlib.nullcontext),
                                 ("bf16_old_geometry", "bf16", old_geometry)):
        torch.manual_seed(0)  # the same seed of the query draw in every run (eval mode seeds it from the key)
        with torch.no_grad(), autocast(a.device, precision), ctx():
            renders[name] = model(sample).render(sample.targets).rgb.float().clamp(0, 1)
    gt = sample.targets.images
    result = {"checkpoint": os.path.basename(a.checkpoint), "sample": sample.key, "device": a.device}
    for name, img in renders.items():
        row = {"psnr_novel_vs_gt": float(psnr(img[novel], gt[novel]).mean())}
        if name != "fp32":
            row["psnr_vs_fp32_all"] = float(psnr(img, renders["fp32"]).mean())
        result[name] = row
        print(name, json.dumps(row))
    if a.out:
        write_json(a.out, result, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
