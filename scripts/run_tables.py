"""Train and evaluate table rows at a small scale and write the paper's tables (markdown + JSON).

    python scripts/run_tables.py --scale tiny --rows pixel_baseline,focusgs,omni_like --steps 200 --schedule-steps 400
    python scripts/run_tables.py --scale tiny --rows ... --steps 200 --eval-only    # reuse runs/<scale>/<name>

A row is ``name`` (a table row, ``focusgs_warp/configs/row/<name>.yaml``) or ``name:config:key=value[:key=value ...]``
(a table row plus dotted overrides, e.g. ``nq625:focusgs:model.completion.n_queries=625``). Each row trains with
``focusgs train --row <config> --scale <scale> trainer.max_steps=SCHEDULE trainer.out_dir=runs/<scale>/<name>``
(resuming an existing run) and is stopped by SIGTERM once its step-STEPS checkpoint exists, so every row is
compared at the same step of the same learning-rate schedule; then ``focusgs eval`` runs on the config's eval
split. The tables go to docs/results/tables_<scale>.md / .json with the command, the machine and the steps:
main comparison, ablation (a)-(d), completion blocks w/o self-/cross-view aggregation, mask variants with
recall / precision / IoU against the oracle error mask, query count and block count. A table is written when
at least one of its rows was run; the N_q and block tables look for rows named ``nq<N>`` and ``blocks<N>``
beside ``focusgs`` (whose own N_q and block count fill its line), the dilation-kernel table for rows named
``k<N>`` (e.g. ``k1:focusgs:model.ambiguity.kernel_size=1``, ``k7:...=7``; the paper's Tab. "kernel"), and a
repeat table pairs ``<row>_seed<N>``
with ``<row>``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))

GROUPS = [
    ("Main comparison", ["pixel_baseline", "omni_like", "focusgs"]),
    ("Ablation (a)-(d)", ["pixel_baseline", "depth_init", "random_completion", "focusgs"]),
    ("Completion blocks: w/o self-context (S.A.) / cross-view (C.A.) aggregation",
     ["no_self_context", "no_cross_view", "focusgs"]),
]
MASK_ROWS = ["mask_oracle", "depth_init", "mask_random", "mask_rgb_edge", "mask_learned", "focusgs"]


def parse_row(spec: str) -> tuple[str, str, list[str]]:
    name, *rest = spec.split(":")
    config, overrides = (rest[0], rest[1:]) if rest else (name, [])
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or not config:
        raise SystemExit(f"--rows: expected name or name:config:key=value..., got {spec!r}")
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise SystemExit(f"--rows: override {bad[0]!r} of row {name!r} is not key=value")
    return name, config, overrides


def train(scale: str, name: str, config: str, overrides: list[str], steps: int, schedule: int) -> str:
    out = os.path.join("runs", scale, name)
    ckpt_dir = os.path.join(ROOT, out, "checkpoints")
    target = os.path.join(ckpt_dir, f"step_{steps:08d}.pt")
    if os.path.exists(target):
        return out
    cmd = [sys.executable, "-m", "focusgs_warp.cli", "train", "--row", config, "--scale", scale,
           f"trainer.max_steps={schedule}", f"trainer.out_dir={out}", "trainer.progress_bar=false",
           "trainer.keep_checkpoints=null", *overrides]  # keep every checkpoint: a later resume must not rotate STEPS out
    if os.path.isdir(ckpt_dir) and os.listdir(ckpt_dir):
        cmd.append("--resume")
    print("+", " ".join(cmd), flush=True)
    proc = subprocess.Popen(cmd, cwd=ROOT)
    while proc.poll() is None:
        if steps < schedule and os.path.exists(target):
            proc.send_signal(signal.SIGTERM)  # finishes the current step and writes its checkpoint
            proc.wait()
            break
        time.sleep(5)
    if proc.returncode not in (0, 130, 143) or not os.path.exists(target):
        raise SystemExit(f"training {name} failed (exit {proc.returncode}) or wrote no {target}")
    return out


def evaluate(out: str, steps: int) -> dict:
    ckpt = os.path.join(out, "checkpoints", f"step_{steps:08d}.pt")
    result = os.path.join(out, f"eval_step{steps}.json")
    cmd = [sys.executable, "-m", "focusgs_warp.cli", "eval", "--checkpoint", ckpt, "--out", result, "--device", "cpu"]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    with open(os.path.join(ROOT, result)) as f:
        return json.load(f)


def _f(v, nd):
    return "n/a" if v is None else f"{v:.{nd}f}"


def _quality_table(results: dict[str, dict], names: list[str], first: str = "row", label=None) -> list[str]:
    label = label or (lambda name: name)
    lines = [f"| {first} | PSNR all | SSIM all | PCC all | PSNR novel | SSIM novel | Gaussians | reconstruction ms | "
             "render ms/view |", "|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        r = results[name]
        a, n, c, t = r["all"], r["novel"], r["counts"], r["latency_ms"]
        lines.append(f"| {label(name)} | {_f(a['psnr'], 2)} | {_f(a['ssim'], 3)} | {_f(a['pcc'], 3)} | {_f(n['psnr'], 2)} | "
                     f"{_f(n['ssim'], 3)} | {c['total']:.0f} | {t['reconstruction']:.0f} | {t['render_per_view']:.1f} |")
    return lines


def _mask_table(results: dict[str, dict], names: list[str]) -> list[str]:
    lines = ["| mask | recall | precision | IoU | mask fraction | PSNR all | SSIM all | PSNR novel |",
             "|---|---|---|---|---|---|---|---|"]
    for name in names:
        r, m = results[name], results[name].get("mask") or {}
        label = "none (depth_init: pixel-aligned, no completion)" if name == "depth_init" else name
        lines.append(f"| {label} | {_f(m.get('recall'), 2)} | {_f(m.get('precision'), 2)} | {_f(m.get('iou'), 2)} | "
                     f"{_f(m.get('fraction'), 2)} | {_f(r['all']['psnr'], 2)} | {_f(r['all']['ssim'], 3)} | "
                     f"{_f(r['novel']['psnr'], 2)} |")
    return lines


def tables(results: dict[str, dict], steps: int, schedule: int, scale: str, command: str) -> str:
    any_r = next(iter(results.values()))
    lines = [f"## Tables at `{scale}` scale (step {steps} of a {schedule}-step schedule, every row)", "",
             f"Command: `{command}`  ",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, CPU only; evaluation on "
             f"{any_r['samples']} test samples from scenes unseen in training.", ""]
    for title, names in GROUPS:
        present = [n for n in names if n in results]
        if len(present) > 1 or (present and present != ["focusgs"]):
            lines += [f"### {title}", "", *_quality_table(results, present), ""]
    masks = [n for n in MASK_ROWS if n in results]
    if any(n.startswith("mask_") for n in masks):
        lines += ["### Mask variants against the oracle error mask", "",
                  "Recall / precision / IoU of each row's query mask against the top-10 % error pixels of its own "
                  "G_base rendered at the input views (pooled per sample, averaged over samples).", "",
                  *_mask_table(results, masks), ""]
    sweeps = (("Query count N_q", "N_q", "nq", lambda r: r["counts"]["completion"]),
              ("Completion block count", "blocks", "blocks", lambda r: r["n_blocks"]),
              ("Dilation kernel size k", "k", "k", lambda r: r["kernel_size"]))
    for title, first, prefix, value in sweeps:
        names = [n for n in results if re.fullmatch(prefix + r"\d+", n)]
        if names and "focusgs" in results:
            ordered = sorted(names + ["focusgs"], key=lambda n: value(results[n]))
            lines += [f"### {title}", "", *_quality_table(results, ordered, first=first,
                                                         label=lambda n: f"{value(results[n]):.0f} ({n})"), ""]
    seeds = [n for n in results if re.fullmatch(r".+_seed\d+", n)]
    if seeds:
        bases = [b for b in dict.fromkeys(n.rsplit("_seed", 1)[0] for n in seeds) if b in results]
        names = [n for b in bases for n in [b] + sorted(x for x in seeds if x.rsplit("_seed", 1)[0] == b)]
        lines += ["### Repeats with another trainer.seed (data order, query sampling; same initial weights)", "",
                  *_quality_table(results, names), ""]
    lines += ["LPIPS: " + (any_r.get("lpips_note") or "see JSON")]
    return "\n".join(lines) + "\n"


def _model_config(out: str, steps: int) -> dict:
    import torch

    ckpt = torch.load(os.path.join(ROOT, out, "checkpoints", f"step_{steps:08d}.pt"), map_location="cpu",
                      weights_only=False)
    return (ckpt.get("config") or {}).get("model", {})


def _n_blocks(model: dict) -> int | None:
    comp = model.get("completion")
    return None if comp is None else comp.get("n_blocks")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="tiny")
    p.add_argument("--rows", default="pixel_baseline,focusgs,omni_like")
    p.add_argument("--steps", type=int, default=200, help="the step whose checkpoint every row is evaluated at")
    p.add_argument("--schedule-steps", type=int, default=None,
                   help="trainer.max_steps of the learning-rate schedule (default: --steps)")
    p.add_argument("--eval-only", action="store_true")
    args = p.parse_args()
    schedule = args.schedule_steps or args.steps
    if schedule < args.steps:
        raise SystemExit(f"--schedule-steps: expected >= --steps ({args.steps}), got {schedule}")
    rows = [parse_row(r.strip()) for r in args.rows.split(",") if r.strip()]
    results = {}
    for name, config, overrides in rows:
        out = os.path.join("runs", args.scale, name)
        if not args.eval_only:
            train(args.scale, name, config, overrides, args.steps, schedule)
        results[name] = evaluate(out, args.steps)
        model = _model_config(out, args.steps)
        results[name]["n_blocks"] = _n_blocks(model)
        results[name]["kernel_size"] = model.get("ambiguity", {}).get("kernel_size")
    command = "python scripts/run_tables.py " + " ".join(sys.argv[1:])
    text = tables(results, args.steps, schedule, args.scale, command)
    os.makedirs(os.path.join(ROOT, "docs", "results"), exist_ok=True)
    base = os.path.join(ROOT, "docs", "results", f"tables_{args.scale}")
    with open(base + ".md", "w") as f:
        f.write(text)
    with open(base + ".json", "w") as f:
        json.dump({r: {k: v for k, v in res.items() if k != "per_sample"} for r, res in results.items()}, f, indent=1)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
