"""Does a depth-init model undo the pseudo depth's per-view scale error? Per-view depth scales against the truth.

    python scripts/depth_scale.py --checkpoint focusgs_warp/assets/demo.pt [--samples 8] [--align] [--out JSON]

The pseudo depth (``data/pseudo_depth.py``, Metric3D's stand-in) is the truth times a per-image scale
``exp(N(0, 0.08))``, a smooth field and per-pixel noise, blurred at edges. Each input view therefore gets its
own scale error, and the six views of a sample disagree with one another by several percent. Row (b) and
FocusGS place G_base at ``d = pseudo * exp(0.2 tanh(x))`` (``depth_residual``): the bounded residual can undo
the error only if the network tells each view's scale from what the views share (cross-view attention). If it
does not, the views' Gaussians sit at mutually inconsistent depths: each input view still renders itself (the
Gaussians are on its rays), but a novel view sees the views' copies of one surface at different depths.

For every input view of ``--samples`` test samples, over the surface pixels inside the ambiguity depth range
that the pseudo depth covers (no hole) and whose truth is within ``--edge-ratio`` of its 3x3 neighbours (off
depth edges, where the blur dominates), this script takes the median of the log ratio to the ground truth of:

- ``pseudo``: the pseudo depth the model was given;
- ``d``: the model's per-pixel depth (``Reconstruction.depth``, after the residual);
- ``z``: the camera-z depth of the view's own G_base centres (``d`` plus the head's offset ``delta``).

Per view these are log scale errors. Reported: their spread over views (std), the spread of each view's error
about its sample's mean (the part that makes views disagree: a common scale of all six views is harmless for
novel views of the same rig, as every view moves together), and the least-squares slope of the model's
per-view error on the pseudo depth's (1: the residual passes the scale error through; 0: it removes it).
``--align`` runs the model with ``model.pixel.depth_align`` on (``focusgs_warp/model/depth_align.py``): ``pseudo``
is then still the depth as given, and the model's rows show what the alignment left.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.data.registry import open_dataset  # noqa: E402
from focusgs_warp.model.depth_fill import window_range  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402


def camera_z(means: torch.Tensor, viewmats: torch.Tensor) -> torch.Tensor:
    """Camera-z depth [V, P] of points ``means`` [V, P, 3] in the views ``viewmats`` [V, 4, 4] (world-to-camera)."""
    r, t = viewmats[:, 2, :3], viewmats[:, 2, 3]
    return (means * r[:, None, :]).sum(-1) + t[:, None]


def smooth_pixels(depth: torch.Tensor, ratio: float) -> torch.Tensor:
    """bool [V, H, W]: surface pixels whose 3x3 surface neighbours' depths lie within a factor ``ratio`` of their
    own (0 = sky, never a neighbour)."""
    surface = depth > 0
    lo, hi = window_range(depth, surface, 3)
    return surface & (hi <= ratio * depth) & (lo >= depth / ratio)


def slope(x: list[float], y: list[float]) -> float:
    """Least-squares slope of ``y`` on ``x`` (both centred)."""
    xt, yt = torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64)
    xt, yt = xt - xt.mean(), yt - yt.mean()
    return float((xt * yt).sum() / (xt * xt).sum().clamp_min(1e-30))


def std(values: list[float]) -> float:
    return float(torch.tensor(values, dtype=torch.float64).std(unbiased=False))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--edge-ratio", type=float, default=1.05,
                   help="a pixel counts when its 3x3 neighbours' true depths are within this factor of its own")
    p.add_argument("--align", action="store_true", help="run the model with model.pixel.depth_align on")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.samples < 1:
        raise ValueError(f"--samples: expected a positive count, got {a.samples}")
    if not a.edge_ratio > 1.0:
        raise ValueError(f"--edge-ratio: expected a factor > 1, got {a.edge_ratio}")
    model, cfg, _ = model_from_checkpoint(a.checkpoint, device=a.device)
    if not cfg.model.pixel.use_depth_init:
        raise ValueError(f"--checkpoint: expected a depth-init row (model.pixel.use_depth_init), got row "
                         f"{cfg.row!r}")
    if a.align:
        model.pixel.config = dataclasses.replace(cfg.model.pixel, depth_align=True)
    near, far = cfg.model.ambiguity.depth_range
    test = open_dataset(cfg.data, "test")
    n = min(a.samples, len(test))
    per_view = {"pseudo": [], "d": [], "z": []}
    centred = {"pseudo": [], "d": [], "z": []}
    pixels = []
    for i in range(n):
        sample = test[i].to(a.device)
        gt, pseudo = sample.inputs.depths, sample.pseudo_depth
        if gt is None or pseudo is None:
            raise ValueError(f"test sample {i}: needs ground-truth input depth and pseudo depth")
        with torch.no_grad():
            recon = model(sample)
        v, h, w = gt.shape
        z = camera_z(recon.base.means[: v * h * w].reshape(v, h * w, 3).double(),
                     sample.inputs.viewmats.double()).reshape(v, h, w)
        keep = smooth_pixels(gt, a.edge_ratio) & (gt > near) & (gt < far) & (pseudo > 0)
        ratios = {"pseudo": pseudo.double(), "d": recon.depth.double(), "z": z}
        errors = {k: [] for k in ratios}
        for j in range(v):
            m = keep[j]
            pixels.append(int(m.sum()))
            for k, value in ratios.items():
                errors[k].append(float(torch.log(value[j][m] / gt[j][m].double()).median()))
        for k, e in errors.items():
            per_view[k] += e
            mean = sum(e) / len(e)
            centred[k] += [x - mean for x in e]
    report = {
        "checkpoint": a.checkpoint, "row": cfg.row, "depth_align": a.align, "samples": n, "views": len(pixels),
        "edge_ratio": a.edge_ratio, "pixels_per_view_median": sorted(pixels)[len(pixels) // 2],
        "log_scale_std": {k: std(e) for k, e in per_view.items()},
        "log_scale_std_within_sample": {k: std(e) for k, e in centred.items()},
        "slope_on_pseudo": {k: slope(per_view["pseudo"], per_view[k]) for k in ("d", "z")},
        "slope_on_pseudo_within_sample": {k: slope(centred["pseudo"], centred[k]) for k in ("d", "z")},
        "per_view_log_scale": per_view,
    }
    print(f"{n} samples, {len(pixels)} views, median {report['pixels_per_view_median']} pixels per view")
    print(f"{'':8s} {'std log scale':>14s} {'within sample':>14s} {'slope on pseudo':>16s} {'within sample':>14s}")
    for k in ("pseudo", "d", "z"):
        s = f"{report['slope_on_pseudo'][k]:16.3f} {report['slope_on_pseudo_within_sample'][k]:14.3f}" \
            if k != "pseudo" else f"{'':16s} {'':14s}"
        print(f"{k:8s} {report['log_scale_std'][k]:14.4f} {report['log_scale_std_within_sample'][k]:14.4f} {s}")
    if a.out:
        write_json(a.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
