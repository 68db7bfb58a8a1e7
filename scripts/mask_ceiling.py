"""How much completion could add under other ambiguity masks: the region ceiling swept over tau_g and the dilation.

    python scripts/mask_ceiling.py --checkpoint RUN/checkpoints/step_00000800.pt [--samples 8]
        [--tau-scales 0.5,1,2] [--kernels 3,5,9] [--out JSON]

``scripts/region_ceiling.py`` bounds the gain of completion with the eval's regions (the targets' ground-truth
depth manifold under the row's query rule): with the pixels outside unchanged, the pooled PSNR can rise at most to
the value with zero error inside. At the gpu scale those regions cover 6.4 % of the target pixels and cap the gain
over the pixel baseline at +0.8 to +0.9 dB, below the +1.0 dB that issue 14 asks for. This script asks what other
masks would allow: from one checkpoint's renders of the test split (a pixel baseline's, normally), for every
``tau_g`` scale (times the row's ``ambiguity.tau_g``) and dilation ``kernel_size``, the regions' pixel fraction,
the PSNR inside / outside, and the gains with perfect regions and with regions at the outside's level. Beside each,
``oracle``: the best any mask of the same size could allow (the same fraction of highest-error pixels of each
view made perfect). Also the RGB-edge mask (Canny of the target images, the paper's RGB-edge row) at each kernel.

Errors are pooled over every target pixel of every sample (the eval averages per sample instead), so the gains
here are pooled-to-pooled. Runs where the checkpoint ran (CPU by default).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.data.registry import open_dataset  # noqa: E402
from focusgs_warp.model.query_sources import liftable_manifold, rgb_edge_mask  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402


def db(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


def ceilings(err_sum_in: float, n_in: int, err_sum_out: float, n_out: int) -> dict:
    """Pooled PSNR now, with perfect regions and with regions at the outside's error (dB), from pooled sums."""
    n = n_in + n_out
    mse_in, mse_out = err_sum_in / max(n_in, 1), err_sum_out / max(n_out, 1)
    pooled = db((err_sum_in + err_sum_out) / n)
    return {"fraction": n_in / n, "psnr_in": db(mse_in) if n_in else None, "psnr_out": db(mse_out),
            "pooled": pooled, "gain_perfect": db(err_sum_out / n) - pooled,
            "gain_at_outside_level": db(mse_out) - pooled}


def oracle_sum(err: torch.Tensor, fraction: float) -> float:
    """Error left outside the per-view top ``fraction`` of pixels of ``err`` [V, H, W] (those made perfect)."""
    v = err.shape[0]
    flat = err.reshape(v, -1)
    k = int(round(fraction * flat.shape[1]))
    if k == 0:
        return float(flat.sum())
    return float(flat.sum() - flat.topk(k, dim=1).values.sum())


def save_panel(path: str, sample, err: torch.Tensor, region: torch.Tensor) -> None:
    """Per novel view a row: GT | squared error (x4, clipped) | the row's regions | the oracle mask of their size."""
    import cv2
    import numpy as np

    fraction = float(region.float().mean())
    v = err.shape[0]
    flat = err.reshape(v, -1)
    k = max(1, int(round(fraction * flat.shape[1])))
    cut = flat.topk(k, dim=1).values[:, -1:]
    oracle = (flat >= cut).reshape(err.shape)
    views = [i for i, nv in enumerate(sample.novel) if nv] if sample.novel else list(range(v))
    gray = lambda m: np.repeat(m.float().cpu().numpy()[..., None], 3, -1)  # noqa: E731
    rows = [np.concatenate([sample.targets.images[i].cpu().numpy(), gray((err[i] * 4).clamp(0, 1)),
                            gray(region[i]), gray(oracle[i])], axis=1) for i in views]
    img = (np.concatenate(rows, axis=0) * 255).round().astype(np.uint8)
    tmp = path + ".tmp.png"
    if not cv2.imwrite(tmp, cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"--png: could not write {path}")
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--samples", type=int, default=8, help="test samples (the first N)")
    p.add_argument("--tau-scales", default="0.5,1,2")
    p.add_argument("--kernels", default="3,5,9")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    p.add_argument("--png", default=None, help="sample 0's novel views: GT | squared error | regions | oracle mask")
    a = p.parse_args(argv)
    scales = [float(s) for s in a.tau_scales.split(",")]
    kernels = [int(k) for k in a.kernels.split(",")]
    if a.samples < 1:
        raise ValueError(f"--samples: expected a positive count, got {a.samples}")
    model, cfg, ckpt = model_from_checkpoint(a.checkpoint, device=a.device)
    amb = cfg.model.ambiguity

    def geometric(variant):
        return lambda sample: liftable_manifold(sample.targets.depths, variant)

    def edges(k):
        return lambda sample: rgb_edge_mask(sample.targets.images, kernel_size=k)

    variants = [("geometric", s, k, geometric(replace(amb, tau_g=amb.tau_g * s, kernel_size=k)))
                for s in scales for k in kernels] + [("rgb_edge", None, k, edges(k)) for k in kernels]
    test = open_dataset(cfg.data, "test")
    n = min(a.samples, len(test))
    # per mask: error sum and pixel count inside, the same outside, the error left by the oracle mask of its size
    sums = {(m, s, k): (0.0, 0, 0.0, 0, 0.0) for m, s, k, _ in variants}
    for i in range(n):
        sample = test[i].to(a.device)
        with torch.no_grad():
            pred = model(sample).render(sample.targets).rgb.clamp(0, 1)
        err = (pred - sample.targets.images).square().mean(-1)  # [V, H, W]
        if sample.targets.depths is None:
            raise ValueError("the test split has no ground-truth target depth: no regions to score")
        total = float(err.sum())
        for m, s, k, mask_of in variants:
            region = mask_of(sample)
            inside, n_in = float(err[region].sum()), int(region.sum())
            this = (inside, n_in, total - inside, region.numel() - n_in, oracle_sum(err, n_in / region.numel()))
            sums[(m, s, k)] = tuple(x + y for x, y in zip(sums[(m, s, k)], this))
        if i == 0 and a.png:
            save_panel(a.png, sample, err, liftable_manifold(sample.targets.depths, amb))
        print(f"sample {i + 1}/{n} done", flush=True)
    rows = []
    print(f"\n{os.path.basename(a.checkpoint)} (row {cfg.row}, step {ckpt.get('step')}), "
          f"{n} test samples, pooled; tau_g {amb.tau_g} at width {amb.tau_g_reference_width}, kernel {amb.kernel_size}")
    print("| mask | tau_g x | kernel | regions cover | PSNR in / out | pooled | + perfect regions | + regions at outside level "
          "| + oracle mask of that size |")
    print("|---|---|---|---|---|---|---|---|---|")
    for m, s, k, _ in variants:
        si, ni, so, no, orc = sums[(m, s, k)]
        row = {"mask": m, "tau_scale": s, "tau_g": None if s is None else amb.tau_g * s, "kernel_size": k,
               **ceilings(si, ni, so, no)}
        row["gain_oracle"] = db(orc / (ni + no)) - row["pooled"]
        rows.append(row)
        pin = "n/a" if row["psnr_in"] is None else f"{row['psnr_in']:.2f}"
        print(f"| {m} | {'-' if s is None else f'{s:g}'} | {k} | {100 * row['fraction']:.1f} % | {pin} / {row['psnr_out']:.2f} | {row['pooled']:.2f} | "
              f"+{row['gain_perfect']:.2f} | +{row['gain_at_outside_level']:.2f} | +{row['gain_oracle']:.2f} |")
    if a.out:
        write_json(a.out, {"checkpoint": a.checkpoint, "row": cfg.row, "step": ckpt.get("step"), "samples": n,
                           "ambiguity": {"tau_g": amb.tau_g, "reference_width": amb.tau_g_reference_width,
                                         "kernel_size": amb.kernel_size}, "rows": rows}, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
