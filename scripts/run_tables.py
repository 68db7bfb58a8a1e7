"""Train and evaluate table rows at a small scale and write the comparison table (markdown + JSON).

    python scripts/run_tables.py --scale tiny --rows pixel_baseline,focusgs,omni_like --steps 300
    python scripts/run_tables.py --scale tiny --rows ... --steps 300 --eval-only   # reuse runs/<scale>/<row>

Each row trains with `focusgs train --config configs/<scale>/<row>.yaml trainer.max_steps=STEPS` (resuming
an existing run up to STEPS), then `focusgs eval` on the config's eval split; the table goes to
docs/results/tables_<scale>.md with the command, the machine and the step counts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def train(scale: str, row: str, steps: int) -> str:
    out = os.path.join(ROOT, "runs", scale, row)
    cmd = [sys.executable, "-m", "focusgs_warp.cli", "train", "--config", f"configs/{scale}/{row}.yaml",
           f"trainer.max_steps={steps}", "trainer.progress_bar=false"]
    if os.path.isdir(os.path.join(out, "checkpoints")) and os.listdir(os.path.join(out, "checkpoints")):
        cmd.append("--resume")
    run(cmd)
    return out


def evaluate(out: str, steps: int) -> dict:
    ckpt = os.path.join(out, "checkpoints", f"step_{steps:08d}.pt")
    result = os.path.join(out, f"eval_step{steps}.json")
    run([sys.executable, "-m", "focusgs_warp.cli", "eval", "--checkpoint", ckpt, "--out", result, "--device", "cpu"])
    with open(result) as f:
        return json.load(f)


def table(results: dict[str, dict], steps: int, scale: str, command: str) -> str:
    def f(v, nd):
        return "n/a" if v is None else f"{v:.{nd}f}"

    lines = [f"## Comparison at `{scale}` scale ({steps} training steps per row)", "",
             f"Command: `{command}`  ", f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"CPU only; evaluation on {next(iter(results.values()))['samples']} test samples from scenes unseen in training.",
             "", "| row | PSNR all | SSIM all | PCC all | PSNR novel | SSIM novel | Gaussians | reconstruction ms | render ms/view |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row, r in results.items():
        a, n, c, t = r["all"], r["novel"], r["counts"], r["latency_ms"]
        lines.append(f"| {row} | {f(a['psnr'], 2)} | {f(a['ssim'], 3)} | {f(a['pcc'], 3)} | {f(n['psnr'], 2)} | "
                     f"{f(n['ssim'], 3)} | {c['total']:.0f} | {t['reconstruction']:.0f} | {t['render_per_view']:.1f} |")
    lines += ["", "LPIPS: " + (next(iter(results.values())).get("lpips_note") or "see JSON")]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="tiny")
    p.add_argument("--rows", default="pixel_baseline,focusgs,omni_like")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--eval-only", action="store_true")
    args = p.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    results = {}
    for row in rows:
        out = os.path.join(ROOT, "runs", args.scale, row) if args.eval_only else train(args.scale, row, args.steps)
        results[row] = evaluate(out, args.steps)
    command = "python scripts/run_tables.py " + " ".join(sys.argv[1:])
    text = table(results, args.steps, args.scale, command)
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
