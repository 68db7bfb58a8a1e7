"""Where the completion queries go, before and after the clip / per-pixel rules (issue "Fidelity", item 1).

    python scripts/query_budget.py --data DATA_224x400 [--data-low DATA_56x100] [--out docs/results/query_budget.md]

For every test bin of ``--data`` (a `focusgs data build` folder, split ``test``) the paper's ambiguity
settings run on the pseudo depth of the input views (what the base places Gaussians at before training)
twice: "before" = raw pseudo depth lifted, length-weighted sampling, tau_g unscaled (the code before the
fix); "after" = the defaults (holes filled, clipped depth lifted, pixels beyond the clip left out,
per-pixel sampling, tau_g scaled with the width). It prints and writes: the mask's share of pixels and of
sky pixels, the distance histogram of the 60,000 queries from the ego origin, and the pseudo depth's
confidence and error against GT inside / outside the mask (what the masked depth term would learn from).
With ``--data-low`` it also reports the mask coverage at that resolution with and without tau_g scaling.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from focusgs_warp.data.dataset import BenchmarkDataset  # noqa: E402
from focusgs_warp.model import query_sources  # noqa: E402
from focusgs_warp.model.depth_fill import fill_depth_holes  # noqa: E402
from focusgs_warp.model.focusgs import Reconstruction  # noqa: E402
from focusgs_warp.model.gaussians import Gaussians  # noqa: E402
from focusgs_warp.presets import preset  # noqa: E402

BINS = (0, 10, 20, 50, 100, 150, float("inf"))


def configs():
    after = preset("focusgs", scale="paper")
    amb = dataclasses.replace(after.ambiguity, lift_clipped=False, query_weighting="length", tau_g_reference_width=None)
    return {"before": (dataclasses.replace(after, ambiguity=amb), False), "after": (after, True)}


def _dummy_base(device) -> Gaussians:
    z = torch.zeros(1, 3, device=device)
    return Gaussians(means=z, quats=torch.tensor([[1.0, 0, 0, 0]]), scales=z + 0.1, opacities=torch.ones(1),
                     colors=z)


def measure(sample, cfg, fill: bool) -> dict:
    depth = fill_depth_holes(sample.pseudo_depth) if fill else sample.pseudo_depth
    recon = Reconstruction(base=_dummy_base("cpu"), depth=depth)
    out = query_sources.sample_anchors(cfg, recon, sample, torch.Generator().manual_seed(0))
    anchors, mask = out.positions, out.mask
    sky = sample.inputs.depths == 0
    dist = torch.linalg.vector_norm(anchors[:, :2], dim=-1)
    hist = [float(((dist >= lo) & (dist < hi)).float().mean()) for lo, hi in zip(BINS[:-1], BINS[1:])]
    conf, gt, pd = sample.pseudo_conf, sample.inputs.depths, sample.pseudo_depth
    surf = (gt > 0) & (pd > 0)
    rel = ((pd - gt).abs() / gt.clamp_min(1e-3))
    inside, outside = mask & surf, ~mask & surf
    return {
        "mask_fraction": float(mask.float().mean()), "sky_share_of_mask": float((mask & sky).sum() / mask.sum().clamp_min(1)),
        "mask_within_20m": float((mask & (gt > 0) & (gt < 20)).sum() / mask.sum().clamp_min(1)),
        "hist": hist, "conf_in": float(conf[mask].mean()), "conf_out": float(conf[~mask].mean()),
        "conf_below_0.1_in": float((conf[mask] < 0.1).float().mean()),
        "relerr_in": float(rel[inside].median()), "relerr_out": float(rel[outside].median()),
    }


def mean(rows: list[dict]) -> dict:
    out = {}
    for k in rows[0]:
        vals = [r[k] for r in rows]
        out[k] = [sum(v) / len(v) for v in zip(*vals)] if isinstance(vals[0], list) else sum(vals) / len(vals)
    return out


def low_res_coverage(root: str) -> dict:
    after = preset("focusgs", scale="paper").ambiguity
    cover = {"tau_g scaled (default)": [], "tau_g = 3 m unscaled": []}
    for s in BenchmarkDataset(root, "test"):
        d = fill_depth_holes(s.pseudo_depth)
        for name, amb in (("tau_g scaled (default)", after),
                          ("tau_g = 3 m unscaled", dataclasses.replace(after, tau_g_reference_width=None))):
            cover[name].append(float((query_sources.manifold_mask(d, amb) & query_sources.liftable(d, amb)[1]).float().mean()))
    return {k: sum(v) / len(v) for k, v in cover.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--data-low", default=None)
    p.add_argument("--out", default="docs/results/query_budget.md")
    args = p.parse_args()
    data = BenchmarkDataset(args.data, "test")
    res = {name: mean([measure(s, cfg, fill) for s in data]) for name, (cfg, fill) in configs().items()}
    h, w = data.size
    lines = [f"## Query budget on {len(data)} test bins at {h}x{w} (pseudo depth, N_q = 60,000)", "",
             f"Command: `python scripts/query_budget.py {' '.join(sys.argv[1:])}`", "",
             "| | mask % px | sky % of mask | mask px < 20 m | " + " | ".join(
                 f"queries {lo:g}-{hi:g} m" for lo, hi in zip(BINS[:-1], BINS[1:])) + " |",
             "|---" * (4 + len(BINS) - 1) + "|"]
    for name, r in res.items():
        lines.append(f"| {name} | {100 * r['mask_fraction']:.1f} | {100 * r['sky_share_of_mask']:.1f} | "
                     f"{100 * r['mask_within_20m']:.1f} | " + " | ".join(f"{100 * x:.1f} %" for x in r["hist"]) + " |")
    r = res["after"]
    lines += ["", "Masked depth target (after): pseudo confidence inside / outside the mask "
              f"{r['conf_in']:.2f} / {r['conf_out']:.2f}; {100 * r['conf_below_0.1_in']:.0f} % of mask pixels have "
              f"confidence < 0.1; median |pseudo - GT| / GT inside / outside {r['relerr_in']:.3f} / {r['relerr_out']:.3f}."]
    if args.data_low:
        cov = low_res_coverage(args.data_low)
        low = BenchmarkDataset(args.data_low, "test").size
        lines += ["", f"Mask coverage at {low[0]}x{low[1]}: " + "; ".join(f"{k} {100 * v:.1f} %" for k, v in cov.items())
                  + f" (at {h}x{w}: {100 * res['after']['mask_fraction']:.1f} %)."]
    text = "\n".join(lines) + "\n"
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
