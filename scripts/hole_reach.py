"""Can completion queries reach the disocclusion holes? Distances from the holes' true 3D points to O_3d.

    python scripts/hole_reach.py --checkpoint RUN/checkpoints/step_00000800.pt [--samples 16] [--out JSON]

The novel views are also scored as rendered and with the ground truth's colour behind the pixels whose true
depth is sky (a perfect sky, everything else kept; the sky is not a Gaussian, so no query can fill it).

Rows that place G_base at the (pseudo) depth leave holes in novel views where the background they disocclude
shows through (``focusgs eval``'s ``coverage``: rendered alpha below 0.5). Completion can fill a hole only if
some query lands near the surface seen there. For every hole pixel of the novel targets this script
back-projects the target's ground-truth depth to its world point X (sky and pixels beyond the depth clip are
left out and counted) and measures the distance from X to the nearest lifted segment of the inputs, for two
segment rules on the same mask (the FocusGS manifold of the checkpoint's predicted input depth, clip rule
included):

- ``paper``: the paper's segments, ``d -+ Delta(d)`` with ``Delta = kappa_rel d + kappa_abs``
  (``ops.lifting.lift_segments``);
- ``span``: each masked pixel's segment stretched over the depth range of its k x k window (k the dilation
  kernel): ``[d_min - Delta(d_min), d_max + Delta(d_max)]``, so a pixel on the foreground side of an edge also
  reaches the background behind it.

The share of hole points within ``--radii`` metres of a segment says how much of the holes the query rule can
reach at all, and the same share for all (valid) novel pixels says how much of the scene it covers: a rule that
reaches the holes only as often as it reaches everything does not target them. The longer ``span`` segments
cover more of everything, so compare both columns. Reach is necessary, not sufficient: queries must also be
drawn there (N_q of them over the union) and learn the right colour.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.data.registry import open_dataset  # noqa: E402
from focusgs_warp.eval import metrics  # noqa: E402
from focusgs_warp.eval.evaluate import HOLE_ALPHA  # noqa: E402
from focusgs_warp.geometry import pixel_rays, project_points  # noqa: E402
from focusgs_warp.model.depth_fill import window_range  # noqa: E402
from focusgs_warp.model.query_sources import liftable, manifold_mask  # noqa: E402
from focusgs_warp.ops.lifting import lift_segments  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.restore import model_from_checkpoint  # noqa: E402

CHUNK = 512


def point_segment_distance(x: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor) -> torch.Tensor:
    """``[P]`` distance from each point of ``x`` [P, 3] to the nearest of the segments ``p0``-``p1`` [S, 3]
    (float64, in chunks of points). Infinity when there are no segments."""
    if p0.shape[0] == 0:
        return torch.full((x.shape[0],), float("inf"), dtype=torch.float64)
    x, p0, p1 = x.double(), p0.double(), p1.double()
    seg = p1 - p0
    len2 = (seg * seg).sum(-1).clamp_min(1e-18)
    out = []
    for i in range(0, x.shape[0], CHUNK):
        rel = x[i:i + CHUNK, None, :] - p0[None]  # [P, S, 3]
        t = ((rel * seg[None]).sum(-1) / len2[None]).clamp(0.0, 1.0)
        out.append(torch.linalg.vector_norm(rel - t[..., None] * seg[None], dim=-1).amin(1))
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)


def world_points(depth: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """World points ``[P, 3]`` of the pixels ``pix`` [P, 3] (view, row, column) at camera-z ``depth`` [V, H, W]."""
    origins, dirs = pixel_rays(Ks.float(), viewmats.float(), depth.shape[1], depth.shape[2])
    v, y, x = pix.unbind(-1)
    return origins[v, y, x] + depth[v, y, x][:, None] * dirs[v, y, x]


def input_visibility(x: torch.Tensor, inputs, rel_tol: float = 0.05, abs_tol: float = 0.3) -> torch.Tensor:
    """``[P]`` int class of world points ``x`` [P, 3] against the input views' ground-truth depth: 0 ``visible``
    (within ``max(rel_tol z, abs_tol)`` of the surface an input pixel sees), 1 ``occluded`` (inside some input
    frustum, behind the surface everywhere it lands), 2 ``free_space`` (in front of the surface an input sees, or
    where the input sees sky, in some view and visible in none: the scene changed between the frames, e.g. a car
    moved), 3 ``outside`` (in no input frustum)."""
    v, h, w = inputs.depths.shape
    uv, z, _ = project_points(x.float(), inputs.Ks.float(), inputs.viewmats.float())
    u, vv = uv[..., 0], uv[..., 1]
    inside = (z > 0.1) & (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
    ui, vi = u.long().clamp(0, w - 1), vv.long().clamp(0, h - 1)
    seen = inputs.depths[torch.arange(v)[:, None], vi, ui]
    tol = torch.maximum(rel_tol * z, torch.full_like(z, abs_tol))
    visible = inside & (seen > 0) & ((seen - z).abs() <= tol)
    front = inside & ((seen <= 0) | (seen > z + tol))
    out = torch.full((x.shape[0],), 3, dtype=torch.long)
    out[inside.any(0)] = 1
    out[front.any(0)] = 2  # front and visible exclude each other in a view; visible anywhere wins below
    out[visible.any(0)] = 0
    return out


VISIBILITY = ("visible", "occluded", "free_space", "outside")


def span_segments(segments, lo: torch.Tensor, hi: torch.Tensor, amb, near_min: float = 0.1):
    """The ``span`` rule's endpoints ``(p0, p1)`` [S, 3] for the paper's ``segments`` (same pixels, same rays)."""
    h, w = segments.image_size
    v, flat = segments.view_index, segments.pixel_index
    d_lo, d_hi = lo[v, flat // w, flat % w], hi[v, flat // w, flat % w]
    t0 = (d_lo - (amb.kappa_rel * d_lo + amb.kappa_abs)).clamp_min(near_min)
    t1 = d_hi + (amb.kappa_rel * d_hi + amb.kappa_abs)
    o, r = segments.origins, segments.dirs
    return o + t0[:, None] * r, o + t1[:, None] * r


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--radii", default="0.25,0.5,1.0", help="comma-separated distances in metres")
    p.add_argument("--reference-pixels", type=int, default=2000,
                   help="valid novel pixels drawn per sample for the whole-scene reference")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.samples < 1:
        raise ValueError(f"--samples: expected a positive count, got {a.samples}")
    try:
        radii = [float(r) for r in a.radii.split(",")]
    except ValueError:
        raise ValueError(f"--radii: expected comma-separated numbers, got {a.radii!r}") from None
    if not radii or min(radii) <= 0:
        raise ValueError(f"--radii: expected positive distances, got {a.radii!r}")
    model, cfg, ckpt = model_from_checkpoint(a.checkpoint, device=a.device)
    amb = cfg.model.ambiguity
    test = open_dataset(cfg.data, "test")
    n = min(a.samples, len(test))
    gen = torch.Generator().manual_seed(0)
    dist = {"hole": {"paper": [], "span": []}, "scene": {"paper": [], "span": []}}
    classes = {"hole": [], "scene": []}
    err_holes = []
    psnr = {"as_rendered": [], "oracle_sky": []}
    counts = {"hole_pixels": 0, "hole_pixels_sky_or_clipped": 0, "segments": 0, "span_length_ratio": [],
              "novel_error": 0.0, "novel_error_holes_sky_or_clipped": 0.0}
    for i in range(n):
        sample = test[i].to(a.device)
        novel = torch.tensor([bool(f) for f in (sample.novel or [])])
        if sample.targets.depths is None or not novel.any():
            raise ValueError(f"test sample {i}: needs ground-truth target depth and novel views")
        with torch.no_grad():
            recon = model(sample)
            out = recon.render(sample.targets)
            alpha = out.alpha
        err = ((out.rgb.clamp(0, 1) - sample.targets.images) ** 2).sum(-1)  # [V, H, W] squared error
        # the same render with the ground truth's colour behind the pixels whose true depth is sky: what a perfect
        # sky would give, everything else kept (per-image PSNR over the novel views, as focusgs eval scores)
        gt_sky = (sample.targets.depths == 0)[..., None]
        with torch.no_grad():  # the row's own sky (black without one) swapped for the truth where the truth is sky
            behind = recon.sky.at(sample.targets) if recon.sky is not None else torch.zeros_like(out.rgb)
        oracle = out.rgb + (1 - out.alpha)[..., None] * torch.where(gt_sky, sample.targets.images - behind, 0.0)
        nv = novel.to(out.rgb.device)
        psnr["as_rendered"].append(float(metrics.psnr(out.rgb.clamp(0, 1)[nv], sample.targets.images[nv]).mean()))
        psnr["oracle_sky"].append(float(metrics.psnr(oracle.clamp(0, 1)[nv], sample.targets.images[nv]).mean()))
        depth, valid = liftable(recon.depth.detach().float(), amb)
        mask = manifold_mask(depth, amb) & valid
        views = sample.inputs
        seg = lift_segments(depth, mask, views.Ks.float(), views.viewmats.float(),
                            kappa_rel=amb.kappa_rel, kappa_abs=amb.kappa_abs)
        lo, hi = window_range(depth, valid, amb.kernel_size)
        s0, s1 = span_segments(seg, lo, hi, amb)
        counts["segments"] += seg.count
        if seg.count:
            counts["span_length_ratio"].append(float(torch.linalg.vector_norm(s1 - s0, dim=-1).sum()
                                                     / seg.lengths().sum()))
        tgt_depth = sample.targets.depths
        t_valid = (tgt_depth > amb.depth_range[0]) & (tgt_depth < amb.depth_range[1])
        t_valid &= novel[:, None, None].to(t_valid.device)
        hole = (alpha < HOLE_ALPHA) & novel[:, None, None].to(alpha.device)
        counts["hole_pixels"] += int(hole.sum())
        counts["hole_pixels_sky_or_clipped"] += int((hole & ~t_valid).sum())
        nov = novel[:, None, None].to(err.device).expand_as(err)
        counts["novel_error"] += float(err[nov].sum())
        counts["novel_error_holes_sky_or_clipped"] += float(err[hole & ~t_valid].sum())
        err_holes.append(err[hole & t_valid])
        pix_hole = torch.nonzero(hole & t_valid)
        pix_all = torch.nonzero(t_valid)
        pick = torch.randperm(pix_all.shape[0], generator=gen)[:a.reference_pixels]
        for key, pix in (("hole", pix_hole), ("scene", pix_all[pick.to(pix_all.device)])):
            x = world_points(tgt_depth, sample.targets.Ks, sample.targets.viewmats, pix)
            dist[key]["paper"].append(point_segment_distance(x, seg.p0, seg.p1))
            dist[key]["span"].append(point_segment_distance(x, s0, s1))
            classes[key].append(input_visibility(x, views))
    reach = {}
    for key, rules in dist.items():
        reach[key] = {}
        for rule, parts in rules.items():
            d = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)
            reach[key][rule] = {"points": int(d.numel()),
                                "median_m": float(d.median()) if d.numel() else None,
                                **{f"within_{r:g}m": float((d <= r).double().mean()) if d.numel() else None
                                   for r in radii}}
    e_hole, c_hole = torch.cat(err_holes), torch.cat(classes["hole"])
    total = counts.pop("novel_error")
    error_share = {"holes_sky_or_clipped": counts.pop("novel_error_holes_sky_or_clipped") / total,
                   **{f"holes_{name}": float(e_hole[c_hole == j].sum()) / total for j, name in enumerate(VISIBILITY)}}
    by_class = {}
    for key in ("hole", "scene"):
        c = torch.cat(classes[key])
        d_paper, d_span = torch.cat(dist[key]["paper"]), torch.cat(dist[key]["span"])
        by_class[key] = {name: {"share": float((c == j).double().mean()),
                                **{f"{rule}_within_{r:g}m": float((d[c == j] <= r).double().mean()) if (c == j).any()
                                   else None for rule, d in (("paper", d_paper), ("span", d_span)) for r in radii}}
                         for j, name in enumerate(VISIBILITY)}
    ratio = counts.pop("span_length_ratio")
    result = {"checkpoint": a.checkpoint, "row": cfg.row, "step": ckpt.get("step"), "samples": n,
              "hole_alpha": HOLE_ALPHA, "kernel_size": amb.kernel_size, "kappa_rel": amb.kappa_rel,
              "kappa_abs": amb.kappa_abs, **counts,
              "span_length_ratio": sum(ratio) / len(ratio) if ratio else None, "reach": reach,
              "by_input_visibility": by_class, "novel_error_share": error_share,
              "novel_psnr": {k: sum(v) / len(v) for k, v in psnr.items()}}
    print(f"{n} test samples of {cfg.row} @ {ckpt.get('step')}: {counts['hole_pixels']} novel hole pixels "
          f"({counts['hole_pixels_sky_or_clipped']} sky or clipped, left out), {counts['segments']} segments; "
          f"span segments {result['span_length_ratio']:.2f}x the paper's total length")
    for key in ("hole", "scene"):
        for rule in ("paper", "span"):
            r = reach[key][rule]
            within = ", ".join(f"{100 * r[f'within_{x:g}m']:.1f} % within {x:g} m" for x in radii
                               if r[f"within_{x:g}m"] is not None)
            print(f"  {key:5s} points, {rule:5s} segments: median {r['median_m']} m; {within}")
    for key in ("hole", "scene"):
        parts = []
        for name in VISIBILITY:
            b = by_class[key][name]
            parts.append(f"{name} {100 * b['share']:.1f} %" + (
                f" (paper/span within 0.5 m: {100 * b['paper_within_0.5m']:.1f} / {100 * b['span_within_0.5m']:.1f} %)"
                if b.get("paper_within_0.5m") is not None else ""))
        print(f"  {key:5s} points by input visibility: " + "; ".join(parts))
    print(f"  novel PSNR {result['novel_psnr']['as_rendered']:.2f} dB as rendered, "
          f"{result['novel_psnr']['oracle_sky']:.2f} dB with the true colour behind the true sky")
    print("  share of the novel views' squared error: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in error_share.items()))
    if a.out:
        write_json(a.out, result, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
