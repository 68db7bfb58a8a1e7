"""Where a checkpoint's error lies with respect to the sky: PSNR on ground-truth sky and surface pixels, input
and novel views apart, and how well its predicted sky alone matches the ground truth's sky.

    python scripts/sky_error.py --checkpoint RUN/checkpoints/step_00000400.pt [--every 4] [--out JSON]

Test samples 0, every, 2 every, ... of the checkpoint's data (online streets: 16 bins, so 4 with the default).
Per sample, G_final over its sky is rendered at every target; a pixel is sky where the target's ground-truth
depth is 0. Each PSNR pools the squared error over the samples' pixels of that kind (mean of the per-sample
MSEs, then -10 log10). Two more numbers about the sky:

- ``sky_head_on_gt_sky``: the predicted sky alone (no Gaussians) against the images on ground-truth sky pixels
  of all targets (absent for a model without a sky);
- ``sh2_fit_on_gt_sky``: the best degree-2 spherical-harmonic fit, linear in colour, of those pixels per sample:
  what the sky head's form could reach at most with a linear output (it has a sigmoid). Its gap to the fit on
  the sky pixels away from any surface (``sh2_fit_on_inner_gt_sky``, a 5 x 5 erosion) is the mixed colour of
  the pixels at silhouettes, which no sky can match.
"""

from __future__ import annotations

import argparse
import json
import math

import torch


def _psnr(mses: list[torch.Tensor]) -> float | None:
    return None if not mses else -10.0 * math.log10(float(torch.stack(mses).mean()))


def _sh2_fit(dirs: torch.Tensor, colour: torch.Tensor) -> torch.Tensor:
    from focusgs_warp.model.sky import sh_basis

    basis = sh_basis(dirs, 2)
    coef = torch.linalg.lstsq(basis, colour).solution
    return ((basis @ coef - colour) ** 2).mean()


def sky_error(checkpoint: str, every: int = 4) -> dict:
    from focusgs_warp.data.registry import open_dataset
    from focusgs_warp.model.sky import ray_directions
    from focusgs_warp.ops.ambiguity import dilate_mask
    from focusgs_warp.restore import model_from_checkpoint

    model, cfg, _ = model_from_checkpoint(checkpoint)
    model.eval()
    data = open_dataset(cfg.data, "test")
    acc = {k: [] for k in ("input_sky", "input_surface", "novel_sky", "novel_surface", "sky_head_on_gt_sky",
                           "sh2_fit_on_gt_sky", "sh2_fit_on_inner_gt_sky")}
    with torch.no_grad():
        for i in range(0, len(data), every):
            sample = data[i]
            targets = sample.targets
            if targets.depths is None:
                raise ValueError(f"checkpoint: its test data has no ground-truth depth (sample {sample.key}), "
                                 "so the sky is unknown")
            recon = model(sample)
            err = ((recon.render(targets).rgb - targets.images) ** 2).mean(-1)
            sky = targets.depths == 0
            novel = torch.tensor(sample.novel, dtype=torch.bool)
            for name, views in (("input", ~novel), ("novel", novel)):
                s, e = sky[views], err[views]
                if bool(s.any()):
                    acc[f"{name}_sky"].append(e[s].mean())
                acc[f"{name}_surface"].append(e[~s].mean())
            if not bool(sky.any()):
                continue
            dirs = ray_directions(targets.Ks, targets.viewmats, targets.height, targets.width)
            inner = ~dilate_mask(~sky, kernel_size=5)  # sky pixels with no surface in their 5 x 5 window
            acc["sh2_fit_on_gt_sky"].append(_sh2_fit(dirs[sky], targets.images[sky]))
            if bool(inner.any()):
                acc["sh2_fit_on_inner_gt_sky"].append(_sh2_fit(dirs[inner], targets.images[inner]))
            if recon.sky is not None:
                acc["sky_head_on_gt_sky"].append(((recon.sky.at(targets)[sky] - targets.images[sky]) ** 2).mean())
    return {"checkpoint": checkpoint, "samples": len(range(0, len(data), every)),
            "psnr": {k: _psnr(v) for k, v in acc.items()}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--every", type=int, default=4, help="use test samples 0, every, 2 every, ... (default 4)")
    p.add_argument("--out", help="write the result as JSON here")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error(f"--every: expected an integer >= 1, got {args.every}")
    result = sky_error(args.checkpoint, args.every)
    print(json.dumps(result["psnr"], indent=1))
    if args.out:
        from focusgs_warp.report import write_json

        write_json(args.out, result, indent=1)


if __name__ == "__main__":
    main()
