"""Per-view PSNR of a checkpoint's bf16 renders against its fp32 ones (``focusgs_warp.eval.precision_check``).

Three rows per target view: bf16 on the fp32 reconstruction's anchors (precision alone, issue 13's >= 40 dB bar),
bf16 on its own anchor draw (as ``focusgs eval --precision bf16`` runs), and fp32 on another draw (the draw's own
spread). CPU is enough (bf16 autocast runs there too)::

    focusgs demo --device cpu --out runs/demo      # writes the demo scene's test split to runs/demo/data
    python scripts/bf16_agreement.py --data runs/demo/data --out docs/results/bf16_agreement_demo.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from focusgs_warp.data.dataset import BenchmarkDataset  # noqa: E402
from focusgs_warp.demo import ASSET  # noqa: E402
from focusgs_warp.eval.precision_check import bf16_agreement_bins  # noqa: E402
from focusgs_warp.model.query_sources import QueryDraw  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=ASSET)
    p.add_argument("--data", required=True, help="a dataset root with a test split (focusgs demo writes one)")
    p.add_argument("--bins", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--query-draw", choices=[d.value for d in QueryDraw], default=None,
                   help="the anchors' draw (ambiguity.query_draw; default: the checkpoint's)")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    model, _, _ = model_from_checkpoint(a.checkpoint, device=a.device)
    if a.query_draw is not None:
        amb = dataclasses.replace(model.config.ambiguity, query_draw=QueryDraw(a.query_draw))
        model.config = dataclasses.replace(model.config, ambiguity=amb)
    result = bf16_agreement_bins(model, BenchmarkDataset(a.data, "test"), a.device, a.bins)
    result = {"checkpoint": os.path.basename(a.checkpoint), "device": a.device,
              "query_draw": model.config.ambiguity.query_draw.value, **result}
    for name, lowest in result["min"].items():
        print(f"{name}: lowest view {lowest:.2f} dB; per view {[round(x, 1) for x in result[name][0]]}")
    if a.out:
        write_json(a.out, result, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
