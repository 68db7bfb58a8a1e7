"""Evaluation: image and depth metrics on all target views and on the novel views alone, Gaussian
counts and latency, written as JSON and a markdown table.

Protocol (Omni-Scene's, ``shared/reference/protocols_and_baselines.md`` 1.8-1.9):
- PSNR / SSIM / LPIPS per target image, averaged over the views of a sample, then over samples.
  ``all`` = every target (18 for driving samples, including the 6 re-rendered inputs), ``novel`` = the
  targets flagged novel (12).
- PCC between the rendered accumulated depth and the relative-depth reference, over all pixels of the
  sample's views (one value per sample), averaged over samples.
- LPIPS is reported as null with the reason when its VGG weights are not available locally.
- Latency: CUDA-synchronised wall clock after ``warmup`` samples, batch 1: reconstruction (backbone ->
  all Gaussians), render per view, and total for all target views.
- Mask diagnostics (rows whose queries come from a 2D mask): recall / precision / IoU of that mask against
  the oracle error mask of the same model's G_base rendered at the input views (top
  ``ambiguity.oracle_top_fraction`` error pixels per view; paper Tab. "ambiguity masks against high-error
  regions"), pooled over the pixels of a sample's views, averaged over samples; computed after the timings.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass, field

import torch

from focusgs_warp.eval import metrics
from focusgs_warp.eval.masks import mask_scores
from focusgs_warp.model.decoder import render
from focusgs_warp.model.query_sources import VOLUME_SOURCES, oracle_target
from focusgs_warp.precision import autocast
from focusgs_warp.report import device_name


@dataclass
class EvalResult:
    """Averages over the evaluated samples (None where a metric is unavailable)."""

    samples: int
    all: dict[str, float | None]
    novel: dict[str, float | None]
    counts: dict[str, float]
    latency_ms: dict[str, float]
    device: str
    lpips_note: str = ""
    mask: dict[str, float | None] | None = None
    """Mean recall / precision / IoU / fraction of the query mask against the oracle error mask, or None."""
    per_sample: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def markdown(self, title: str = "") -> str:
        def f(v, nd=3):
            return "n/a" if v is None else f"{v:.{nd}f}"

        lines = [f"### {title}" if title else "", f"{self.samples} samples on {self.device}", "",
                 "| views | PSNR | SSIM | LPIPS | PCC |", "|---|---|---|---|---|"]
        for name in ("all", "novel"):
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

    ``score_mask=False`` skips the query-mask diagnostics (an extra G_base render at the input views), e.g.
    in latency / memory benchmarks. ``precision`` ("fp32" | "bf16") of the networks (focusgs_warp.precision).
    """
    device = sample.inputs.images.device
    _sync(device)
    t0 = time.perf_counter()
    with autocast(device, precision):
        recon = model(sample)
    _sync(device)
    t1 = time.perf_counter()
    out = render(recon.gaussians, sample.targets)
    _sync(device)
    t2 = time.perf_counter()
    pred = out.rgb.clamp(0, 1)
    gt = sample.targets.images
    row = {"key": sample.key, "all": _scores(pred, gt, lpips_fn), "counts": recon.counts()}
    novel = [i for i, n in enumerate(sample.novel) if n] if sample.novel else []
    row["novel"] = _scores(pred[novel], gt[novel], lpips_fn) if novel else None
    ref = sample.target_rel_depth
    row["all"]["pcc"] = None if ref is None else float(metrics.pcc(out.depth, ref))
    if row["novel"] is not None:
        row["novel"]["pcc"] = None if ref is None else float(metrics.pcc(out.depth[novel], ref[novel]))
    views = sample.targets.count
    row["latency_ms"] = {"reconstruction": (t1 - t0) * 1e3, "render_per_view": (t2 - t1) * 1e3 / views,
                         "total": (t2 - t0) * 1e3}
    row["mask"] = _mask_scores(model, recon, sample) if score_mask else None
    return row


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


def _mean_mask(rows) -> dict[str, float | None] | None:
    scored = [r["mask"] for r in rows if r.get("mask") is not None]
    return {k: statistics.fmean(m[k] for m in scored) for k in scored[0]} if scored else None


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
        counts={k: statistics.fmean(r["counts"][k] for r in rows) for k in rows[0]["counts"]},
        latency_ms={k: statistics.median(r["latency_ms"][k] for r in timed) for k in timed[0]["latency_ms"]},
        device=device_name(device),
        lpips_note=lpips_note,
        mask=_mean_mask(rows),
        per_sample=rows,
    )
