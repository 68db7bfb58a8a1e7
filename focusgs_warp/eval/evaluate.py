"""Evaluation: image and depth metrics on all target views and on the novel views alone, Gaussian
counts and latency, written as JSON and a markdown table.

Protocol (Omni-Scene's, ``shared/reference/protocols_and_baselines.md`` 1.8-1.9):
- PSNR / SSIM / LPIPS per target image, averaged over the views of a sample, then over samples.
  ``all`` = every target (18 for driving samples, including the 6 re-rendered inputs), ``novel`` = the
  targets flagged novel (12), ``input`` = the re-rendered inputs (6; pixel-aligned Gaussians should
  reproduce them).
- PCC between the rendered accumulated depth and the relative-depth reference, over all pixels of the
  sample's views (one value per sample), averaged over samples.
- LPIPS is reported as null with the reason when its VGG weights are not available locally.
- Latency: CUDA-synchronised wall clock after ``warmup`` samples, batch 1: reconstruction (backbone ->
  all Gaussians), render per view, and total for all target views.
- Mask diagnostics (rows whose queries come from a 2D mask): recall / precision / IoU of that mask against
  the oracle error mask of the same model's G_base rendered at the input views (top
  ``ambiguity.oracle_top_fraction`` error pixels per view; paper Tab. "ambiguity masks against high-error
  regions"), pooled over the pixels of a sample's views, averaged over samples; computed after the timings.
- Regions (``regions``; where completion acts, issue "A trained FocusGS"): at every target view, the
  ambiguity manifold of the ground-truth depth with the query rule (``ambiguity`` options: scaled tau_g,
  dilation, the clip range), the same pixels for every row. PSNR of the pooled pixels inside and outside
  it per sample, the fraction it covers, and for rows with extra Gaussians (completion / volume) their
  share of the rendered weight inside and outside (the sum of G_comp's compositing weights in G_final), and the
  PSNR inside and outside of the same model's G_base rendered alone (over its sky): G_final's PSNR minus this is
  what the extra Gaussians add there (negative where they cover good base Gaussians with worse colour).
  None when the targets have no ground-truth depth (real data). Computed after the timings, with the mask
  diagnostics.
- Holes (``coverage``): per view group (novel, input), the fraction of target pixels where the rendered
  alpha is below 0.5 (the black background shows through: nothing covers a disocclusion) and the share of
  the group's squared RGB error that sits in them, pooled over the pixels of a sample's views. With a predicted
  sky (``model.sky``) such pixels are mostly sky seen through on purpose, so ``surface_holes_*`` and
  ``surface_hole_error_share_*`` count only the holes where the ground truth has a surface (GT depth > 0):
  the sky shows where a surface should be. None without a sky or without GT depth.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass, field

import torch

from focusgs_warp.eval import metrics
from focusgs_warp.eval.masks import mask_scores
from focusgs_warp.model.decoder import render
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.query_sources import VOLUME_SOURCES, liftable_manifold, oracle_target
from focusgs_warp.precision import autocast, check_precision
from focusgs_warp.report import device_name


@dataclass
class EvalResult:
    """Averages over the evaluated samples (None where a metric is unavailable)."""

    samples: int
    all: dict[str, float | None]
    novel: dict[str, float | None]
    input: dict[str, float | None]
    counts: dict[str, float]
    latency_ms: dict[str, float]
    device: str
    precision: str = "fp32"
    """The networks' precision the renders were made in ("fp32" | "bf16", focusgs_warp.precision)."""
    lpips_note: str = ""
    mask: dict[str, float | None] | None = None
    """Mean recall / precision / IoU / fraction of the query mask against the oracle error mask, or None."""
    regions: dict[str, float | None] | None = None
    """Means of the per-sample region scores (module docstring), or None."""
    coverage: dict[str, float | None] | None = None
    """Means of the per-sample hole scores (module docstring), or None."""
    per_sample: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def markdown(self, title: str = "") -> str:
        def f(v, nd=3):
            return "n/a" if v is None else f"{v:.{nd}f}"

        lines = [f"### {title}" if title else "", f"{self.samples} samples on {self.device}, {self.precision}", "",
                 "| views | PSNR | SSIM | LPIPS | PCC |", "|---|---|---|---|---|"]
        for name in ("all", "novel", "input"):
            m = getattr(self, name)
            lines.append(f"| {name} | {f(m['psnr'], 2)} | {f(m['ssim'])} | {f(m['lpips'])} | {f(m['pcc'])} |")
        c, t = self.counts, self.latency_ms
        lines += ["", f"Gaussians: base {c['base']:.0f}, completion {c['completion']:.0f}, volume {c['volume']:.0f}, "
                  f"total {c['total']:.0f}",
                  f"Latency (median ms): reconstruction {t['reconstruction']:.1f}, render/view {t['render_per_view']:.2f}, "
                  f"total {t['total']:.1f}"]
        if self.mask is not None:
            m = self.mask
            lines.append(f"Query mask vs oracle error mask: recall {f(m['recall'])}, precision {f(m['precision'])}, "
                         f"IoU {f(m['iou'])} (mask covers {f(m['fraction'])} of the input pixels)")
        if self.regions is not None:
            r = self.regions
            lines.append(f"Ambiguity regions at the targets (cover {f(r['fraction'])}): PSNR inside {f(r['psnr_in'], 2)}, "
                         f"outside {f(r['psnr_out'], 2)}; extra Gaussians' share of the rendered weight inside "
                         f"{f(r['extra_weight_in'])}, outside {f(r['extra_weight_out'])}")
            if r.get("base_psnr_in") is not None:
                lines.append(f"G_base alone there: PSNR inside {f(r['base_psnr_in'], 2)}, outside {f(r['base_psnr_out'], 2)}")
        if self.coverage is not None:
            h = self.coverage
            lines.append(f"Holes (rendered alpha < {HOLE_ALPHA}): novel views {f(h['holes_novel'])} of the pixels, "
                         f"{f(h['hole_error_share_novel'])} of their squared error; input views "
                         f"{f(h['holes_input'])}, {f(h['hole_error_share_input'])}")
            if h.get("surface_holes_novel") is not None:
                lines.append(f"Holes where the ground truth has a surface (the sky shows through elsewhere): novel "
                             f"views {f(h['surface_holes_novel'])} of the pixels, {f(h['surface_hole_error_share_novel'])} "
                             f"of their squared error; input views {f(h['surface_holes_input'])}, "
                             f"{f(h['surface_hole_error_share_input'])}")
        if self.lpips_note:
            lines.append(f"LPIPS: {self.lpips_note}")
        return "\n".join(lines)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _scores(pred, target, lpips_fn) -> dict[str, float | None]:
    out = {"psnr": float(metrics.psnr(pred, target).mean()), "ssim": float(metrics.ssim(pred, target).mean())}
    out["lpips"] = float(lpips_fn(pred, target).mean()) if lpips_fn is not None else None
    return out


@torch.no_grad()
def evaluate_sample(model, sample, *, lpips_fn=None, score_mask: bool = True, precision: str = "fp32") -> dict:
    """Metrics, counts and timings of one sample (on the model's device).

    ``score_mask=False`` skips the query-mask and region diagnostics (extra renders: G_base at the input views,
    the extra Gaussians' weights at the targets), e.g. in latency / memory benchmarks. ``precision`` ("fp32" | "bf16") of the networks (focusgs_warp.precision).
    """
    device = sample.inputs.images.device
    _sync(device)
    t0 = time.perf_counter()
    with autocast(device, precision):
        recon = model(sample)
    _sync(device)
    t1 = time.perf_counter()
    out = recon.render(sample.targets)
    _sync(device)
    t2 = time.perf_counter()
    pred = out.rgb.clamp(0, 1)
    gt = sample.targets.images
    row = {"key": sample.key, "all": _scores(pred, gt, lpips_fn), "counts": recon.counts()}
    novel = [i for i, n in enumerate(sample.novel) if n] if sample.novel else []
    inputs = [i for i, n in enumerate(sample.novel) if not n] if sample.novel else []
    ref = sample.target_rel_depth
    row["all"]["pcc"] = None if ref is None else float(metrics.pcc(out.depth, ref))
    for name, views in (("novel", novel), ("input", inputs)):
        row[name] = _scores(pred[views], gt[views], lpips_fn) if views else None
        if row[name] is not None:
            row[name]["pcc"] = None if ref is None else float(metrics.pcc(out.depth[views], ref[views]))
    surface = sample.targets.depths > 0 if recon.sky is not None and sample.targets.depths is not None else None
    row["coverage"] = _coverage(out.alpha, pred, gt, {"novel": novel, "input": inputs}, surface=surface)
    views = sample.targets.count
    row["latency_ms"] = {"reconstruction": (t1 - t0) * 1e3, "render_per_view": (t2 - t1) * 1e3 / views,
                         "total": (t2 - t0) * 1e3}
    row["mask"] = _mask_scores(model, recon, sample) if score_mask else None
    row["regions"] = _region_scores(model.config, recon, sample, pred) if score_mask else None
    return row


HOLE_ALPHA = 0.5
"""A target pixel is a hole where the rendered alpha is below this."""


def _coverage(alpha, pred, target, groups: dict[str, list[int]], *, surface=None) -> dict[str, float | None]:
    """Per view group: the fraction of pixels that are holes and their share of the squared error, and the same
    for holes on ground-truth surface pixels when ``surface`` [V, H, W] is given (module docstring)."""
    hole = alpha < HOLE_ALPHA
    err = (pred - target).square().mean(-1)
    out: dict[str, float | None] = {}
    for prefix, holes in (("", hole), ("surface_", None if surface is None else hole & surface)):
        for name, views in groups.items():
            out[f"{prefix}holes_{name}"] = out[f"{prefix}hole_error_share_{name}"] = None
            if views and holes is not None:
                h, e = holes[views], err[views]
                total = float(e.sum())
                out[f"{prefix}holes_{name}"] = float(h.float().mean())
                out[f"{prefix}hole_error_share_{name}"] = float(e[h].sum()) / total if total > 0 else None
    return out


def _region_scores(config, recon, sample, pred) -> dict[str, float | None] | None:
    """PSNR inside / outside the targets' ambiguity regions and the extra Gaussians' weight share (module docstring)."""
    depth = sample.targets.depths
    if depth is None:
        return None
    region = liftable_manifold(depth, config.ambiguity)

    def psnr_in_out(rgb) -> tuple[float | None, float | None]:  # pooled over the pixels inside / outside
        err = (rgb - sample.targets.images).square().mean(-1)
        return tuple(float(-10 * torch.log10(err[m].mean().clamp_min(1e-10))) if m.any() else None
                     for m in (region, ~region))

    psnr_in, psnr_out = psnr_in_out(pred)
    scores = {"fraction": float(region.float().mean()), "psnr_in": psnr_in, "psnr_out": psnr_out,
              "extra_weight_in": None, "extra_weight_out": None, "base_psnr_in": None, "base_psnr_out": None}
    if recon.extra is not None:
        # G_base alone over the same sky: what the extra Gaussians add (or take away) inside and outside
        base = render(recon.base, sample.targets, sky=recon.sky).rgb.clamp(0, 1)
        scores["base_psnr_in"], scores["base_psnr_out"] = psnr_in_out(base)
        # colour 1 on the extra Gaussians, 0 on G_base, black background: the red channel is their weight sum
        g = recon.gaussians
        marker = torch.zeros_like(g.colors)
        marker[recon.base.count:] = 1.0
        weight = render(Gaussians(g.means, g.quats, g.scales, g.opacities, marker), sample.targets).rgb[..., 0]
        scores["extra_weight_in"] = float(weight[region].mean()) if region.any() else None
        scores["extra_weight_out"] = float(weight[~region].mean()) if (~region).any() else None
    return scores


def _mask_scores(model, recon, sample) -> dict[str, float] | None:
    """The query mask scored against the oracle error mask of this model's G_base (None without a 2D mask)."""
    config = model.config
    if recon.mask is None or recon.used_fallback or config.query_source in VOLUME_SOURCES:
        return None  # no mask, or queries that do not come from it (row (c) draws them in the volume)
    s = mask_scores(recon.mask, oracle_target(recon, sample, config.ambiguity.oracle_top_fraction))
    return {"recall": s.overall_recall, "precision": s.overall_precision, "iou": s.overall_iou,
            "fraction": float(recon.mask.float().mean())}


def _mean(rows, key, metric):
    vals = [r[key][metric] for r in rows if r[key] is not None and r[key].get(metric) is not None]
    return statistics.fmean(vals) if vals else None


def _mean_of(rows, key) -> dict[str, float | None] | None:
    """Per-entry means of the dicts ``row[key]`` (:func:`_mean` of each entry), or None where no row has one."""
    scored = next((r[key] for r in rows if r.get(key) is not None), None)
    return None if scored is None else {k: _mean(rows, key, k) for k in scored}


def evaluate(model, samples, *, device, warmup: int = 2, lpips_fn=None, lpips_note: str = "",
             precision: str = "fp32") -> EvalResult:
    """Evaluate ``model`` on an iterable of Samples; the first ``warmup`` are also timed out of the latency."""
    model.eval()
    rows = []
    for sample in samples:
        rows.append(evaluate_sample(model, sample.to(device), lpips_fn=lpips_fn, precision=precision))
    if not rows:
        raise ValueError("samples: expected at least one sample to evaluate")
    timed = rows[warmup:] if len(rows) > warmup else rows
    names = ("psnr", "ssim", "lpips", "pcc")
    return EvalResult(
        samples=len(rows),
        all={m: _mean(rows, "all", m) for m in names},
        novel={m: _mean(rows, "novel", m) for m in names},
        input={m: _mean(rows, "input", m) for m in names},
        counts={k: statistics.fmean(r["counts"][k] for r in rows) for k in rows[0]["counts"]},
        latency_ms={k: statistics.median(r["latency_ms"][k] for r in timed) for k in timed[0]["latency_ms"]},
        device=device_name(device),
        precision=check_precision(precision).value,
        lpips_note=lpips_note,
        mask=_mean_of(rows, "mask"),
        regions=_mean_of(rows, "regions"),
        coverage=_mean_of(rows, "coverage"),
        per_sample=rows,
    )
