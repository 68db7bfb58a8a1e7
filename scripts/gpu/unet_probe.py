"""Where the pixel branch's time goes on CUDA, and what layout / compilation would buy (issue 13, item 3).

The paper preset's multi-view U-Net alone (6 views x 224 x 400, 130 input channels, widths 128-512, the preset's
attention scopes), in bf16 autocast, forward (no grad) and forward + backward, medians of ``--repeats`` with
synchronised wall time after ``--warmup`` runs. Variants, side by side in one process:

- ``eager``: the model as it runs today (NCHW);
- ``channels_last``: weights and input in channels-last (cuDNN's native bf16 layout; torch's CUDA GroupNorm
  still makes its input contiguous, so this shows what the conversions cost);
- ``eager_joint``: as ``eager`` with every level attending over all six views (the scope sweep; same weights);
- ``compile``: ``torch.compile`` of the U-Net (default mode, whose layout optimisation picks channels-last for
  the convolutions itself; the first call's time, compilation included, is reported separately);
- ``bf16_norms`` (also ``channels_last_bf16_norms``): GroupNorm and LayerNorm run on the bf16 activations
  (statistics still accumulated in float32 by the kernels) instead of CUDA autocast's float32 policy for them,
  whose float32 outputs make the SiLU after them and the next convolution's cast move ~2.5x the bytes
  (docs/results/gpu_h200.md, the roofline; CPU autocast already runs them in bf16).

Also the top CUDA kernels of one eager forward (torch.profiler), so the table says where the time goes.

    python scripts/gpu/unet_probe.py --out $OUT/unet_probe.json
"""

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

from focusgs_warp.bench.model import model_config  # noqa: E402
from focusgs_warp.bench.timing import synchronize, time_median_ms  # noqa: E402
from focusgs_warp.model.pixel_branch import MultiViewUNet  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402


def _norm_in_input_dtype(module: torch.nn.Module):
    """``module.forward`` for a GroupNorm / LayerNorm that normalises in its input's dtype under autocast."""
    def forward(x):
        with torch.autocast(x.device.type, enabled=False):
            w = None if module.weight is None else module.weight.to(x.dtype)
            b = None if module.bias is None else module.bias.to(x.dtype)
            if isinstance(module, torch.nn.GroupNorm):
                return F.group_norm(x, module.num_groups, w, b, module.eps)
            return F.layer_norm(x, module.normalized_shape, w, b, module.eps)

    return forward


def bf16_norms(net: torch.nn.Module) -> torch.nn.Module:
    """``net`` with every GroupNorm and LayerNorm normalising in its input's dtype (see the module docstring)."""
    for m in net.modules():
        if isinstance(m, (torch.nn.GroupNorm, torch.nn.LayerNorm)):
            m.forward = _norm_in_input_dtype(m)
    return net


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--row", default="pixel_baseline")
    p.add_argument("--variants", default="eager,channels_last,bf16_norms,eager_joint,compile")
    p.add_argument("--device", default="cuda", help="cpu: a smoke run of the script (use a small --size)")
    p.add_argument("--size", default="224x400")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev, (h, w) = a.device, (int(v) for v in a.size.split("x"))
    cuda = dev == "cuda"
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True
    with tempfile.TemporaryDirectory() as tmp:
        cfg = model_config(a.row, "paper", h, w, [], tmp).pixel
    c_in = cfg.channels + (2 if cfg.use_depth_init else 0)
    name = torch.cuda.get_device_name() if cuda else "cpu"
    result = {"device": name, "torch": torch.__version__, "size": [h, w], "config": str(cfg), "rows": []}
    print(f"{name}, torch {torch.__version__}; U-Net input [6, {c_in}, {h}, {w}], bf16 autocast")
    sync = lambda: synchronize(dev)  # noqa: E731
    bf16 = lambda: torch.autocast(dev, torch.bfloat16)  # noqa: E731

    def median(fn) -> float:
        return round(time_median_ms(fn, device=dev, warmup=a.warmup, repeats=a.repeats)["median_ms"], 2)

    x0 = torch.randn(6, c_in, h, w, device=dev)
    base = MultiViewUNet(c_in, cfg).to(dev)

    # Where the time goes: top kernels of one eager forward.
    activity = torch.profiler.ProfilerActivity.CUDA if cuda else torch.profiler.ProfilerActivity.CPU
    with torch.no_grad(), bf16():
        for _ in range(2):
            base(x0)
        sync()
        with torch.profiler.profile(activities=[activity]) as prof:
            base(x0)
            sync()
    table = prof.key_averages().table(sort_by=("cuda_time_total" if cuda else "cpu_time_total"), row_limit=25)
    result["eager_forward_profile"] = table
    print(table[:5000])

    for variant in a.variants.split(","):
        layout = torch.channels_last if "channels_last" in variant else torch.contiguous_format
        # "joint" variants: every level's attention over all six views (the preset attends per view at the two
        # fine levels); the parameters are the same, only the key set changes.
        net = MultiViewUNet(c_in, replace(cfg, attn_scopes=None) if "joint" in variant else cfg).to(dev)
        net.load_state_dict(base.state_dict())
        net = net.to(memory_format=layout)
        if "bf16_norms" in variant:
            net = bf16_norms(net)
        x = x0.contiguous(memory_format=layout)
        fn = torch.compile(net) if variant.startswith("compile") else net
        row = {"variant": variant}
        try:
            t0 = time.perf_counter()
            with torch.no_grad(), bf16():
                ref = base(x0).float()
                got = fn(x).float()
            sync()
            row["first_call_s"] = round(time.perf_counter() - t0, 1)
            row["max_abs_diff_vs_eager"] = None if "joint" in variant else float((got - ref).abs().max())

            def fwd():
                with torch.no_grad(), bf16():
                    fn(x)

            xg = x.detach().clone().requires_grad_(True)

            def fwd_bwd():
                with bf16():
                    y = fn(xg)
                y.float().square().mean().backward()

            row["forward_ms"] = median(fwd)
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            row["forward_backward_ms"] = median(fwd_bwd)
            if cuda:
                row["train_peak_mb"] = round(torch.cuda.max_memory_allocated() / 2**20)
        except Exception as e:  # a variant that cannot run here (no Triton, say) is reported, not fatal
            row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        result["rows"].append(row)
        print(json.dumps(row), flush=True)
        write_json(a.out, result, indent=1)  # after every variant: a run cut off by its time limit keeps what it measured
        del net, fn
        if cuda:
            torch.cuda.empty_cache()


if __name__ == "__main__":
    main()
