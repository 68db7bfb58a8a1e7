"""How much completion can add at most, from a row's eval JSON: the ceiling set by where it acts.

FocusGS adds Gaussians only where the ambiguity regions are (``focusgs eval``'s ``regions``: the manifold of the
targets' ground-truth depth under the query rule; G_comp carried 40 % of the rendered weight inside and 2 %
outside on 2026-12-15). If every pixel outside stays as it is, the pooled PSNR over all target pixels can rise at
most to the value with the regions' error set to zero, and to the value with the regions as good as the rest:

    MSE_all = f MSE_in + (1 - f) MSE_out,   PSNR = -10 log10 MSE
    perfect regions: -10 log10((1 - f) MSE_out);   regions at the outside's level: -10 log10(MSE_out)

``f`` is the regions' pixel fraction. The eval's headline PSNR is a mean over views, not pooled; the pooled value
is printed beside it, and the gains are pooled-to-pooled.

    python scripts/region_ceiling.py docs/results/gpu_h200_2026-12-15/pixel_baseline_step1000_eval.json ...
"""

from __future__ import annotations

import argparse
import json
import math
import os


def ceiling(fraction: float, psnr_in: float, psnr_out: float) -> dict:
    """Pooled PSNR now, with perfect regions, and with regions at the outside's error (all in dB)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction: expected a pixel fraction in [0, 1), got {fraction!r}")
    mse_in, mse_out = 10 ** (-psnr_in / 10), 10 ** (-psnr_out / 10)
    pooled = -10 * math.log10(fraction * mse_in + (1 - fraction) * mse_out)
    perfect = -10 * math.log10((1 - fraction) * mse_out)
    level = -10 * math.log10(mse_out)
    return {"fraction": fraction, "psnr_in": psnr_in, "psnr_out": psnr_out, "pooled": pooled,
            "perfect_regions": perfect, "gain_perfect": perfect - pooled,
            "regions_at_outside_level": level, "gain_at_outside_level": level - pooled}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evals", nargs="+", help="eval JSON files (focusgs eval --out)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    rows = []
    print("| eval | regions cover | PSNR in / out | pooled | perfect regions | regions at the outside's level | "
          "headline PSNR all |")
    print("|---|---|---|---|---|---|---|")
    for path in a.evals:
        with open(path) as f:
            d = json.load(f)
        r = d.get("regions")
        if not r or r.get("psnr_in") is None:
            raise ValueError(f"{path}: no region scores (eval with ground-truth target depth, score_mask on)")
        row = {"eval": os.path.basename(path), **ceiling(r["fraction"], r["psnr_in"], r["psnr_out"]),
               "headline_psnr_all": d.get("all", {}).get("psnr")}
        rows.append(row)
        print(f"| {row['eval']} | {100 * row['fraction']:.1f} % | {row['psnr_in']:.2f} / {row['psnr_out']:.2f} | "
              f"{row['pooled']:.2f} | {row['perfect_regions']:.2f} (+{row['gain_perfect']:.2f}) | "
              f"{row['regions_at_outside_level']:.2f} (+{row['gain_at_outside_level']:.2f}) | "
              f"{row['headline_psnr_all']:.2f} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
