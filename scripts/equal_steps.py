"""Evaluate rows trained side by side at the highest step they all have a checkpoint for (equal steps).

    python scripts/equal_steps.py --work /tmp/focusgs_run --rows focusgs,pixel_baseline --out OUT/equal_steps.json

Rows sharing one GPU reach different steps in the same minutes (FocusGS about a third of the pixel baseline's at
the gpu scale), and a comparison at unequal steps says little. ``scripts/gpu_train.py`` runs keep their
checkpoints in ``WORK/<row>/checkpoints``; with ``trainer.checkpoint_every=100 trainer.keep_checkpoints=null``
(as ``scripts/gpu/train_two.sh`` sets) every row has the steps 100, 200, ...; this script picks the highest
step common to all rows, runs ``focusgs eval`` on each row's checkpoint there and writes the evaluations into
one JSON (one file: a GPU call sends back at most 8).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)

from focusgs_warp.train.checkpoint import list_checkpoints  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402


def checkpoint_steps(folder: str) -> dict[int, str]:
    """{step: path} of the checkpoints in ``folder`` (names ``step_XXXXXXXX.pt``)."""
    return {int(os.path.basename(p)[len("step_"):-len(".pt")]): p for p in list_checkpoints(folder)}


def common_step(steps_per_row: dict[str, dict[int, str]]) -> int:
    """The highest step every row has a checkpoint for; a clear error when there is none."""
    shared = set.intersection(*(set(s) for s in steps_per_row.values()))
    if not shared:
        have = {row: sorted(s)[-3:] for row, s in steps_per_row.items()}
        raise SystemExit(f"--rows: no step with a checkpoint in every row (last steps: {have})")
    return max(shared)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="the folder gpu_train.py trained in (--work)")
    ap.add_argument("--rows", required=True, help="comma-separated rows (folders under --work)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--out", required=True, help="JSON output path")
    args = ap.parse_args(argv)
    rows = [r for r in args.rows.split(",") if r]
    steps = {row: checkpoint_steps(os.path.join(args.work, row, "checkpoints")) for row in rows}
    step = common_step(steps)
    result = {"step": step, "rows": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for row in rows:
            out = os.path.join(tmp, f"{row}.json")
            subprocess.run([sys.executable, "-m", "focusgs_warp.cli", "eval", "--checkpoint", steps[row][step],
                            "--device", args.device, "--precision", "fp32", "--out", out], cwd=ROOT, check=True)
            with open(out) as f:
                result["rows"][row] = json.load(f)
    write_json(args.out, result, indent=1)
    for row, e in result["rows"].items():
        print(f"step {step} {row}: all {e['all']['psnr']:.2f} novel {e['novel']['psnr']:.2f} "
              f"input {e['input']['psnr']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
