"""How many device operations a reconstruction and a training step issue, per stage (runs on CPU).

    python scripts/launch_profile.py [--rows pixel_baseline,focusgs] [--scale gpu] [--resolution 112x200]
        [--set completion.attention.sampler=warp]

A GPU runs a small model like the `gpu` scale's at 112x200 only as fast as the host can issue its kernels: each
torch operator and each Warp launch costs several microseconds of host time, and every host-device sync
(`.item()`, `.tolist()`, `nonzero`, a boolean-mask index) drains the queue. Those counts do not depend on the
device, so they can be taken on CPU. The script counts, per stage of ``FocusGS.forward`` ("backbone", "pixel",
"queries", "completion", "volume"), then for rendering the 18 targets and for the backward of one training
sample:
- torch operators as they reach the dispatcher (a ``TorchDispatchMode``), less the views that alias their input:
  one per kernel launch, roughly; inside "completion" split by block part (self-context, attention, FFN,
  compensation; what is left under "completion" is the query embedding, norms and glue);
- Warp launches (``wp.launch``);
- syncs: operators that read a device value back to the host (``_local_scalar_dense``, ``nonzero``, ...), and
  Warp arrays read back with ``.numpy()`` (counts and flags of the sparse grid build).

Timings are not printed on purpose: a CPU time says nothing about a GPU's. What is printed instead (``--card``) is
the operator-level roofline of ``focusgs_warp.bench.roofline``: per stage, the FLOPs, attention exponentials and
bytes of the operators, and the shortest time that card could run them in, one kernel per operator (a floor for
eager execution). On CPU the dtypes are CPU autocast's (see that module); ``focusgs bench model --floor`` counts
the same on CUDA beside the measured stages.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

import warp as wp  # noqa: E402

from focusgs_warp.bench.model import model_config, synthetic_sample  # noqa: E402
from focusgs_warp.bench.roofline import CARDS, Counter, counting, summary  # noqa: E402
from focusgs_warp.model.focusgs import FocusGS  # noqa: E402
from focusgs_warp.precision import autocast, configure  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.train.losses import FocusGSLoss, LossConfig  # noqa: E402
from focusgs_warp.train.objective import Objective  # noqa: E402

def attribute_submodules(model: FocusGS, counter: Counter) -> None:
    """Inside "completion", count under "completion/<part>" for the self-context, attention, FFN and compensation."""
    completion = getattr(model, "completion", None)
    if completion is None:
        return
    for name in ("self_context", "attention", "ffn", "compensation"):
        for block in completion.blocks:
            part = getattr(block, name, None)
            if part is None:
                continue
            outer = []
            part.register_forward_pre_hook(lambda m, a, n=name, st=outer: counter_enter(counter, st, n))
            part.register_forward_hook(lambda m, a, o, st=outer: setattr(counter, "stage", st.pop()))


def counter_enter(counter: Counter, outer: list, name: str) -> None:
    outer.append(counter.stage)
    counter.stage = f"{counter.stage}/{name}"


def profile_row(row: str, scale: str, height: int, width: int, weights_dir: str, overrides=(), *,
                precision: str = "fp32", card: dict | None = None, train: bool = True) -> dict:
    torch.manual_seed(0)
    configure(precision)
    model = FocusGS(model_config(row, scale, height, width, list(overrides), weights_dir)).eval()
    sample = synthetic_sample(height, width, device="cpu")
    objective = Objective(FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)))
    with torch.no_grad(), autocast("cpu", precision):  # warm-up: Warp compiles, lazy buffers
        model(sample).render(sample.targets)
    counter = Counter(card, tf32=precision == "bf16")
    attribute_submodules(model, counter)
    result = dict(row=row, scale=scale, resolution=[height, width], precision=precision, overrides=list(overrides))
    with counting(counter):
        with counter, torch.no_grad(), autocast("cpu", precision):
            recon = model(sample, stage=counter.at)
            with counter.at("render"):
                recon.render(sample.targets)
        result["inference"] = summary(counter)
        if train:
            model.train()
            counter.reset()
            with counter:
                with counter.at("train_forward"), autocast("cpu", precision):
                    loss = objective(model, sample)[0]
                with counter.at("train_backward"):
                    loss.backward()
            result["train_sample"] = summary(counter)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default="pixel_baseline,focusgs")
    ap.add_argument("--scale", default="gpu")
    ap.add_argument("--resolution", default="112x200", help="HxW")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                    help="bf16: CPU autocast, so the roofline sees bf16 tensors (CPU's autocast lists are close to, "
                         "not the same as, CUDA's)")
    ap.add_argument("--card", choices=sorted(CARDS), help="print the operator-level roofline for this card")
    ap.add_argument("--no-train", action="store_true", help="inference only (the paper preset's backward is large)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="model config override KEY=VALUE below model (repeatable), as focusgs bench model --set")
    ap.add_argument("--out", help="JSON output path")
    args = ap.parse_args(argv)
    height, width = (int(v) for v in args.resolution.split("x"))
    card = CARDS[args.card] if args.card else None
    wp.init()
    results = []
    with tempfile.TemporaryDirectory() as weights_dir:
        for row in args.rows.split(","):
            r = profile_row(row, args.scale, height, width, weights_dir, args.overrides, precision=args.precision,
                            card=card, train=not args.no_train)
            if card is not None:
                r["card"] = dict(name=args.card, **card)
            results.append(r)
            extra = f", overrides {args.overrides}" if args.overrides else ""
            print(f"\n{row} at the {args.scale} scale, {height}x{width}, {args.precision}{extra} "
                  "(torch operators / Warp launches / syncs)")
            print("| part | torch ops | warp launches | syncs | sync operators |\n|---|---|---|---|---|")
            parts = [p for p in ("inference", "train_sample") if p in r]
            for part in parts:
                for stage, c in r[part].items():
                    ops = ", ".join(f"{k} {v}" for k, v in sorted(c["sync_ops"].items()))
                    print(f"| {part}: {stage} | {c['ops']} | {c['warp']} | {c['syncs']} | {ops} |")
            if card is not None:
                print(f"\nroofline on {args.card} (lower bound, eager, one kernel per torch operator; a Warp "
                      "launch: its arrays' bytes only)")
                print("| part | GFLOP | G exp | GB moved (torch / Warp) | bound ms | of which compute / exp / memory / "
                      "Warp ms | top operators (ms) |\n|---|---|---|---|---|---|---|")
                for part in parts:
                    for stage, c in r[part].items():
                        f = c["roofline"]
                        top = ", ".join(f"{n} {t:.2f}" for n, t in list(f["top_ops_ms"].items())[:4])
                        print(f"| {part}: {stage} | {f['gflop']:.1f} | {f['gexp']:.2f} | {f['gbytes']:.2f} / "
                              f"{f['warp_gbytes']:.2f} | {f['ms']:.2f} | {f['ms_compute']:.2f} / {f['ms_exp']:.2f} / "
                              f"{f['ms_memory']:.2f} / {f['ms_warp']:.2f} | {top} |")
    if args.out:
        write_json(args.out, results, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
