"""An operator-level roofline: what each stage of a model could take at best on a given card (CPU or CUDA).

A :class:`Counter` (a ``TorchDispatchMode``) sees every torch operator as it reaches the dispatcher and, with a
card, counts its matmul/conv FLOPs (``torch.utils.flop_counter``'s formulas), the softmax exponentials of fused
attention (one per query-key score) and the bytes its tensors occupy (inputs read, outputs written; gathers read
about what they write). Each operator gets the shortest time the card could run it in,
``max(FLOPs / dense peak, exponentials / special-function rate, bytes / memory bandwidth)``; summed per stage,
that is a floor for eager execution, one kernel per operator. Launch gaps, syncs and kernels below peak come on
top; fusion (torch.compile) can go below it only by cutting the elementwise operators' bytes. A Warp launch (seen
through :func:`counting`) counts its array arguments' bytes, each touched once, and no FLOPs: a loose floor (the
rasterizer reads its Gaussians once per tile they touch). It also counts host syncs (operators whose result the
host waits for, and Warp arrays read back with ``.numpy()``).

Counted on CPU, the dtypes are those of CPU autocast, whose lists differ from CUDA's (CUDA runs ``group_norm`` and
``layer_norm`` in float32, CPU in bf16; CPU runs ``grid_sampler`` in float32); counted on CUDA
(``focusgs bench model --floor``) they are the real ones. Used by ``scripts/launch_profile.py`` and
``focusgs bench model --floor``.
"""

from __future__ import annotations

import collections
import contextlib

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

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
        import warp as wp  # here, not at the top: the torch-only GPU probe imports this module without Warp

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


def card_for_device(device: torch.device | str) -> str:
    """The :data:`CARDS` key of a CUDA device from its name (an H100 SXM or an H200); other devices are a ValueError."""
    device = torch.device(device)
    if device.type != "cuda":
        raise ValueError(f"--floor: auto needs a CUDA device, got {device}; name a card, one of {sorted(CARDS)}")
    name = torch.cuda.get_device_name(device)
    if "H200" in name:
        return "h200"
    if "H100" in name and not any(k in name for k in ("PCIe", "NVL")):
        return "h100-sxm"
    raise ValueError(f"--floor: no peak rates for {name!r}; name a card, one of {sorted(CARDS)}")


@contextlib.contextmanager
def counting(counter: Counter):
    """Within: Warp launches, ``wp.array.numpy`` and ``torch.Tensor.tolist`` reads are counted by ``counter`` too
    (not the torch operators: enter ``counter`` itself for those; ``tolist`` reads without dispatching one)."""
    import warp as wp

    launch, numpy, tolist = wp.launch, wp.array.numpy, torch.Tensor.tolist

    def counted_launch(kernel, *args, **kwargs):
        counter.warp[counter.stage] += 1
        if counter.card is not None:
            counter.add_warp_launch(list(kwargs.get("inputs", ())) + list(kwargs.get("outputs", ())) + list(args))
        return launch(kernel, *args, **kwargs)

    def counted_numpy(array):  # a Warp array read back to the host (a count, an overflow flag): a sync on CUDA
        counter.syncs[counter.stage] += 1
        counter.sync_names[counter.stage]["wp.array.numpy"] += 1
        return numpy(array)

    def counted_tolist(tensor):  # a tensor read back to the host as Python values: a sync on CUDA
        counter.syncs[counter.stage] += 1
        counter.sync_names[counter.stage]["tolist"] += 1
        return tolist(tensor)

    wp.launch, wp.array.numpy, torch.Tensor.tolist = counted_launch, counted_numpy, counted_tolist
    try:
        yield counter
    finally:
        wp.launch, wp.array.numpy, torch.Tensor.tolist = launch, numpy, tolist


def summary(counter: Counter) -> dict:
    """Per stage: operators, Warp launches, syncs (by operator) and, with a card, the roofline (GFLOP, G exp, GB,
    floor ms split by what bounds it, the eight costliest operators)."""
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


__all__ = ["CARDS", "Counter", "attention_cost", "card_for_device", "counting", "op_cost", "summary"]
