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
an operator-level roofline: for every torch operator its matmul/conv FLOPs (``torch.utils.flop_counter``'s
formulas), the softmax exponentials of fused attention, and the bytes its tensors occupy (inputs read, outputs
written; gathers read about what they write), turned into the shortest time that card could run it in
(``max(FLOPs / peak, exponentials / special-function rate, bytes / memory bandwidth)``), summed per stage. That is a
lower bound for eager execution, one kernel per operator: launch gaps, syncs and poor kernels come on top, and
fusion (torch.compile) can go below it only by cutting the bytes of the elementwise operators. A Warp launch
counts its array arguments' bytes, each touched once, and no FLOPs: a loose bound (the rasterizer reads its
Gaussians once per tile they touch).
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
from focusgs_warp.precision import autocast, configure  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402
from focusgs_warp.train.losses import FocusGSLoss, LossConfig  # noqa: E402
from focusgs_warp.train.objective import Objective  # noqa: E402

# peak rates of the cards: NVIDIA's datasheets (dense tensor-core FLOP/s, HBM bytes/s); special functions (exp2 on the
# SFUs, ~3.9e12/s on an H100 SXM: the FlashAttention-3 paper, ../shared/reference/speed_anchors.md), same on H200
CARDS = {
    "h100-sxm": dict(bf16=989.4e12, tf32=494.7e12, fp32=66.9e12, exp=3.9e12, bytes=3.35e12),
    "h200": dict(bf16=989.4e12, tf32=494.7e12, fp32=66.9e12, exp=3.9e12, bytes=4.8e12),
}
# operators that read about as many bytes of their source as they write (not the whole source tensor)
GATHER_OPS = {"index": 1, "index_select": 1, "gather": 1, "embedding": 1, "grid_sampler_2d": 4,
              "grid_sampler_3d": 8}
ALLOC_OPS = {"empty", "empty_like", "new_empty", "new_empty_strided", "empty_strided", "zeros_like", "new_zeros",
             "zeros", "ones_like", "full", "full_like", "scalar_tensor", "lift_fresh"}


def _tensors(tree):
    return [t for t in torch.utils._pytree.tree_leaves(tree) if isinstance(t, torch.Tensor)]


def _nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


def attention_cost(name: str, args) -> tuple[float, float]:
    """(FLOPs, exponentials) of a fused attention forward or backward from its q, k, v shapes (B, H, L, D)."""
    q, k, v = args[1:4] if name.endswith("_backward") else args[0:3]
    b, h, lq, d = q.shape
    lk, dv = k.shape[-2], v.shape[-1]
    flops = 2.0 * b * h * lq * lk * (d + dv)  # Q K^T and P V
    exps = float(b * h * lq * lk)
    if name.endswith("_backward"):  # recomputes P, then dV, dP, dQ, dK: 2.5x the forward's matmuls, P again
        flops *= 2.5
    return flops, exps


def op_cost(func, args, kwargs, out, *, tf32: bool, card: dict) -> dict:
    """FLOPs, exponentials, bytes and the roofline time (s) of one dispatched operator on ``card``."""
    from torch.utils.flop_counter import flop_registry
    name = func._overloadpacket.__name__
    flops = exps = 0.0
    if "scaled_dot_product" in name and "attention" in name:
        flops, exps = attention_cost(name, args)
    elif func._overloadpacket in flop_registry:
        flops = float(flop_registry[func._overloadpacket](*args, **(kwargs or {}), out_val=out))
    ins, outs = _tensors((args, kwargs)), _tensors(out)
    if name in ALLOC_OPS:
        moved = 0
    elif name in GATHER_OPS and ins:
        written = sum(_nbytes(t) for t in outs)
        moved = written * (1 + GATHER_OPS[name]) + sum(_nbytes(t) for t in ins[1:] if t.dtype in (torch.int64,
                                                                                               torch.int32))
    else:
        moved = sum(_nbytes(t) for t in ins) + sum(_nbytes(t) for t in outs)
    dtype = ins[0].dtype if ins else torch.float32
    peak = card["bf16"] if dtype in (torch.bfloat16, torch.float16) else card["tf32" if tf32 else "fp32"]
    times = dict(compute=flops / peak, exp=exps / card["exp"], memory=moved / card["bytes"])
    bound = max(times, key=times.get)
    return dict(name=name, flops=flops, exps=exps, bytes=float(moved), seconds=times[bound], bound=bound)


# operators whose result the host has to wait for (data-dependent shapes or a scalar read)
SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "unique_dim", "_unique2", "unique_consecutive",
            "repeat_interleave", "bincount", "index.Tensor_hacked_twin"}


class Counter(TorchDispatchMode):
    """Counts the dispatched torch operators and the Warp launches under the current stage name."""

    def __init__(self, card: dict | None = None, tf32: bool = False) -> None:
        super().__init__()
        self.card, self.tf32 = card, tf32
        self.reset()

    def reset(self) -> None:
        self.stage = "other"
        self.ops = collections.Counter()
        self.syncs = collections.Counter()
        self.sync_names = collections.defaultdict(collections.Counter)
        self.warp = collections.Counter()
        self.cost = collections.defaultdict(collections.Counter)  # stage -> flops, exps, bytes, s, s_<bound>
        self.op_seconds = collections.defaultdict(collections.Counter)  # stage -> operator name -> s

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if not func.is_view:  # views and reshapes that alias their input launch nothing
            self.ops[self.stage] += 1
            if self.card is not None:
                c = op_cost(func, args, kwargs, out, tf32=self.tf32, card=self.card)
                acc = self.cost[self.stage]
                acc.update(flops=c["flops"], exps=c["exps"], bytes=c["bytes"], s=c["seconds"])
                acc["s_" + c["bound"]] += c["seconds"]
                self.op_seconds[self.stage][c["name"]] += c["seconds"]
        name = func.__name__.split(".")[0] if "." in func.__name__ else func.__name__
        bool_index = name == "index" and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] if len(args) > 1 else []) or [])
        if name in SYNC_OPS or bool_index:
            self.syncs[self.stage] += 1
            self.sync_names[self.stage][name] += 1
        return out

    def add_warp_launch(self, arrays) -> None:
        """A Warp launch's bytes: every array argument touched once (its FLOPs are not known here, so 0)."""
        moved = sum(a.size * wp.types.type_size_in_bytes(a.dtype) for a in arrays if isinstance(a, wp.array))
        seconds = moved / self.card["bytes"]
        acc = self.cost[self.stage]
        acc.update(warp_bytes=float(moved), s_warp=seconds, s=seconds)
        self.op_seconds[self.stage]["warp launches"] += seconds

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


def _summary(counter: Counter) -> dict:
    out = {}
    for k in list(counter.ops):
        entry = dict(ops=counter.ops[k], warp=counter.warp[k], syncs=counter.syncs[k],
                     sync_ops=dict(counter.sync_names[k]))
        if counter.card is not None:
            c = counter.cost[k]
            top = counter.op_seconds[k].most_common(8)
            entry["roofline"] = dict(gflop=c["flops"] / 1e9, gexp=c["exps"] / 1e9, gbytes=c["bytes"] / 1e9,
                                     warp_gbytes=c["warp_bytes"] / 1e9, ms=c["s"] * 1e3,
                                     **{f"ms_{b}": c[f"s_{b}"] * 1e3 for b in ("compute", "exp", "memory", "warp")},
                                     top_ops_ms={n: t * 1e3 for n, t in top})
        out[k] = entry
    return out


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
    launch = wp.launch

    def counted_launch(kernel, *args, **kwargs):
        counter.warp[counter.stage] += 1
        if counter.card is not None:
            counter.add_warp_launch(list(kwargs.get("inputs", ())) + list(kwargs.get("outputs", ())) + list(args))
        return launch(kernel, *args, **kwargs)

    def counted_numpy(array):  # a Warp array read back to the host (a count, an overflow flag): a sync on CUDA
        counter.syncs[counter.stage] += 1
        counter.sync_names[counter.stage]["wp.array.numpy"] += 1
        return numpy(array)

    wp.launch = counted_launch
    numpy, wp.array.numpy = wp.array.numpy, counted_numpy
    result = dict(row=row, scale=scale, resolution=[height, width], precision=precision, overrides=list(overrides))
    try:
        with counter, torch.no_grad(), autocast("cpu", precision):
            recon = model(sample, stage=counter.at)
            with counter.at("render"):
                recon.render(sample.targets)
        result["inference"] = _summary(counter)
        if train:
            model.train()
            counter.reset()
            with counter:
                with counter.at("train_forward"), autocast("cpu", precision):
                    loss = objective(model, sample)[0]
                with counter.at("train_backward"):
                    loss.backward()
            result["train_sample"] = _summary(counter)
    finally:
        wp.launch, wp.array.numpy = launch, numpy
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
