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

Timings are not printed on purpose: a CPU time says nothing about a GPU's.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import sys
import tempfile

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

import warp as wp  # noqa: E402

from focusgs_warp.bench.model import model_config, synthetic_sample  # noqa: E402
from focusgs_warp.model.focusgs import FocusGS  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.train.losses import FocusGSLoss, LossConfig  # noqa: E402
from focusgs_warp.train.objective import Objective  # noqa: E402

# operators whose result the host has to wait for (data-dependent shapes or a scalar read)
SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "unique_dim", "_unique2", "unique_consecutive",
            "repeat_interleave", "bincount", "index.Tensor_hacked_twin"}


class Counter(TorchDispatchMode):
    """Counts the dispatched torch operators and the Warp launches under the current stage name."""

    def __init__(self) -> None:
        super().__init__()
        self.reset()

    def reset(self) -> None:
        self.stage = "other"
        self.ops = collections.Counter()
        self.syncs = collections.Counter()
        self.sync_names = collections.defaultdict(collections.Counter)
        self.warp = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func.is_view:  # views and reshapes that alias their input launch nothing
            self.ops[self.stage] += 1
        name = func.__name__.split(".")[0] if "." in func.__name__ else func.__name__
        bool_index = name == "index" and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] if len(args) > 1 else []) or [])
        if name in SYNC_OPS or bool_index:
            self.syncs[self.stage] += 1
            self.sync_names[self.stage][name] += 1
        return func(*args, **(kwargs or {}))

    @contextlib.contextmanager
    def at(self, name: str):
        previous, self.stage = self.stage, name
        try:
            yield
        finally:
            self.stage = previous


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


def profile_row(row: str, scale: str, height: int, width: int, weights_dir: str, overrides=()) -> dict:
    torch.manual_seed(0)
    model = FocusGS(model_config(row, scale, height, width, list(overrides), weights_dir)).eval()
    sample = synthetic_sample(height, width, device="cpu")
    objective = Objective(FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)))
    with torch.no_grad():  # warm-up: Warp compiles, lazy buffers
        model(sample).render(sample.targets)
    counter = Counter()
    attribute_submodules(model, counter)
    launch = wp.launch

    def counted_launch(kernel, *args, **kwargs):
        counter.warp[counter.stage] += 1
        return launch(kernel, *args, **kwargs)

    def counted_numpy(array):  # a Warp array read back to the host (a count, an overflow flag): a sync on CUDA
        counter.syncs[counter.stage] += 1
        counter.sync_names[counter.stage]["wp.array.numpy"] += 1
        return numpy(array)

    wp.launch = counted_launch
    numpy, wp.array.numpy = wp.array.numpy, counted_numpy
    try:
        with counter, torch.no_grad():
            recon = model(sample, stage=counter.at)
            with counter.at("render"):
                recon.render(sample.targets)
        inference = {k: dict(ops=counter.ops[k], warp=counter.warp[k], syncs=counter.syncs[k],
                             sync_ops=dict(counter.sync_names[k])) for k in list(counter.ops)}
        model.train()
        counter.reset()
        with counter:
            with counter.at("train_forward"):
                loss = objective(model, sample)[0]
            with counter.at("train_backward"):
                loss.backward()
        train = {k: dict(ops=counter.ops[k], warp=counter.warp[k], syncs=counter.syncs[k],
                         sync_ops=dict(counter.sync_names[k])) for k in list(counter.ops)}
    finally:
        wp.launch, wp.array.numpy = launch, numpy
    return dict(row=row, scale=scale, resolution=[height, width], overrides=list(overrides), inference=inference,
                train_sample=train)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default="pixel_baseline,focusgs")
    ap.add_argument("--scale", default="gpu")
    ap.add_argument("--resolution", default="112x200", help="HxW")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="model config override KEY=VALUE below model (repeatable), as focusgs bench model --set")
    ap.add_argument("--out", help="JSON output path")
    args = ap.parse_args(argv)
    height, width = (int(v) for v in args.resolution.split("x"))
    wp.init()
    results = []
    with tempfile.TemporaryDirectory() as weights_dir:
        for row in args.rows.split(","):
            r = profile_row(row, args.scale, height, width, weights_dir, args.overrides)
            results.append(r)
            extra = f", overrides {args.overrides}" if args.overrides else ""
            print(f"\n{row} at the {args.scale} scale, {height}x{width}{extra} "
                  "(torch operators / Warp launches / syncs)")
            print("| part | torch ops | warp launches | syncs | sync operators |\n|---|---|---|---|---|")
            for part in ("inference", "train_sample"):
                for stage, c in r[part].items():
                    ops = ", ".join(f"{k} {v}" for k, v in sorted(c["sync_ops"].items()))
                    print(f"| {part}: {stage} | {c['ops']} | {c['warp']} | {c['syncs']} | {ops} |")
    if args.out:
        write_json(args.out, results, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
