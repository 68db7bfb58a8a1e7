"""One row, start to finish, inside one GPU call: streets -> train -> evaluate -> results and weights.

    python scripts/gpu_train.py --row focusgs --out $OUT [--minutes 7] [--work /tmp/run] [--name NAME] [key=value ...]

1. the row at the ``gpu`` scale (``focusgs_warp/configs``; + overrides) with ``data.kind=online``: the train and test streets are generated
   in parallel on the machine's cores (``data.root``), bins are ray-cast on the GPU at every step.
2. ``focusgs train`` in a subprocess; after ``--minutes`` it gets SIGTERM, saves a checkpoint and stops (the
   schedule is ``trainer.max_steps``: choose it so the run ends inside the budget, then SIGTERM never fires).
3. ``focusgs eval`` on the test split (fixed bins of streets training never sees), fp32; with ``--bf16-check``
   also the per-view PSNR between fp32 and bf16 renders of the same bins, on the same anchors and on bf16's own draw.
4. Into ``--out`` (few files: one GPU call sends back at most 8): summary.json (the eval JSON, the run, the last
   logged training scalars), compare.png (novel views of test bin 0: GT | render | depth | where G_comp acts),
   and unless ``--no-weights`` the weights (fp16, weights only, with the run config) as ``weights.pt`` or,
   above 15 MiB, ``weights.pt.part00``, ``part01``, ... (``cat`` them back together). The training log stays
   in ``--work`` unless ``--log`` copies it; its last lines before the eval are in summary.json
   (``train_log_tail``) either way.

A ``--work`` that already holds this row's checkpoints is refused unless ``--resume`` is given: on 2026-12-21 a
second run of a row on a warm machine failed at once (the trainer refuses such an out_dir), and the script then
evaluated the earlier run's checkpoint and reported it as the new run's. A training exit other than 0 or 143
(SIGTERM at the time limit) is printed and kept in the summary (``train_exit``) beside the log tail.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
PART = 15 * 2**20


def run(cmd, log, timeout=None):
    print("+", " ".join(cmd), flush=True)
    with open(log, "a") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)  # the trainer saves a checkpoint and exits 143
            return proc.wait()


def export_parts(ckpt_path: str, out: str) -> list[str]:
    """fp16 weights-only export of ``ckpt_path`` into ``out``, split into <= 15 MiB parts when larger."""
    from focusgs_warp.train.checkpoint import export_weights

    path = os.path.join(out, "weights.pt")
    export_weights(ckpt_path, path, half=True)
    size = os.path.getsize(path)
    if size <= PART:
        return [path]
    parts = []
    with open(path, "rb") as f:
        for i in range(0, size, PART):
            part = f"{path}.part{i // PART:02d}"
            with open(part, "wb") as g:
                g.write(f.read(PART))
            parts.append(part)
    os.remove(path)
    return parts


def earlier_checkpoint(run_dir: str, resume: bool) -> str | None:
    """The error message when ``run_dir`` holds checkpoints of an earlier run and ``resume`` is off, else None."""
    from focusgs_warp.train.checkpoint import latest_checkpoint

    found = latest_checkpoint(os.path.join(run_dir, "checkpoints"))
    if found is None or resume:
        return None
    return (f"--work: {os.path.dirname(run_dir)!r} already holds checkpoints of this row ({found}); "
            "pass another --work for a new run, or --resume to continue that one")


def log_tail(path: str, lines: int = 30) -> list[str]:
    """The last ``lines`` lines of the training log (warnings left out), for the summary that travels back."""
    with open(path, errors="replace") as f:
        kept = [line.rstrip("\n") for line in f if "warn" not in line.lower()]
    return kept[-lines:]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--row", required=True)
    p.add_argument("--name", help="the run's folder and file names under --work (default: the row); two runs of "
                   "one row side by side, e.g. with and without an option, need two names")
    p.add_argument("--out", required=True)
    p.add_argument("--work", default="/tmp/focusgs_run")
    p.add_argument("--minutes", type=float, default=7.0)
    p.add_argument("--device", default="cuda")
    p.add_argument("--bf16-check", action="store_true")
    p.add_argument("--no-weights", action="store_true", help="skip the weights export (rows that are not shipped)")
    p.add_argument("--log", action="store_true", help="copy the training log into --out")
    p.add_argument("--resume", action="store_true", help="continue the row's run in --work (default: refuse one)")
    p.add_argument("overrides", nargs="*")
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    os.makedirs(a.work, exist_ok=True)
    name = a.name or a.row
    if not name or os.sep in name or name in (".", ".."):
        p.error(f"--name: expected a folder name without {os.sep!r}, got {name!r}")
    log = os.path.join(a.work, f"{name}.log")
    run_dir = os.path.join(a.work, name)
    refused = earlier_checkpoint(run_dir, a.resume)
    if refused:
        p.error(refused)
    cfg = ["--row", a.row, "--scale", "gpu"] + (["--resume"] if a.resume else [])
    over = [f"trainer.out_dir={run_dir}", "trainer.progress_bar=false", f"data.root={a.work}/streets", *a.overrides]
    t0 = time.time()
    py = [sys.executable, "-m", "focusgs_warp.cli"]
    rc = run(py + ["train", *cfg, "--device", a.device, *over], log, timeout=a.minutes * 60)
    train_s = time.time() - t0
    from focusgs_warp.train.checkpoint import latest_checkpoint

    train_tail = log_tail(log)  # before the eval appends to the same log
    if rc not in (0, 143):
        print(f"gpu_train: training exited with {rc}; its log ends:", *train_tail[-15:], sep="\n", flush=True)
    ckpt = latest_checkpoint(os.path.join(run_dir, "checkpoints"))
    if ckpt is None:
        print(f"gpu_train: no checkpoint in {run_dir} (training exit {rc})", file=sys.stderr)
        return 1
    # fp32, as the GPU rows so far were scored (eval's own default is bf16 on CUDA)
    run(py + ["eval", "--checkpoint", ckpt, "--device", a.device, "--precision", "fp32",
              "--out", os.path.join(a.work, f"{name}_eval.json")], log)

    summary = {"row": a.row, "name": name, "train_exit": rc, "train_seconds": train_s,
               "checkpoint": os.path.basename(ckpt), "overrides": a.overrides, "train_log_tail": train_tail}
    import torch

    from focusgs_warp.eval.compare import save_compare
    from focusgs_warp.data.registry import open_dataset
    from focusgs_warp.restore import model_from_checkpoint
    from focusgs_warp.eval.precision_check import bf16_agreement_bins

    model, rcfg, _ = model_from_checkpoint(ckpt, device=a.device)
    test = open_dataset(rcfg.data, "test")  # the online kind loads its streets once, for both uses below
    sample = test[0].to(a.device)
    with torch.no_grad():
        save_compare(model(sample), sample, os.path.join(a.out, "compare.png"))
    if a.bf16_check:
        summary["bf16"] = bf16_agreement_bins(model, test, a.device, 4)
    if not a.no_weights:
        summary["weights"] = [os.path.basename(x) for x in export_parts(ckpt, a.out)]
    with open(os.path.join(a.work, f"{name}_eval.json")) as f:
        summary["eval"] = json.load(f)
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        logged = [json.loads(line) for line in f if line.strip()]
    summary["train_log"] = logged[-40:]
    if a.log:
        shutil.copy(log, os.path.join(a.out, "train.log"))
    from focusgs_warp.report import write_json

    write_json(os.path.join(a.out, "summary.json"), summary, indent=1)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
