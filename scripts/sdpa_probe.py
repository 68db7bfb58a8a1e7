"""Which scaled-dot-product-attention kernel each U-Net attention of a row can use, and what each one costs.

    python scripts/sdpa_probe.py [--row focusgs] [--scale paper] [--resolution 224x400] [--device cuda]
                                 [--precision fp32,bf16] [--out JSON]

On an H200 the paper preset's pixel branch took 880-940 ms and 36 GB in fp32 against 53-57 ms in bf16
(docs/results/gpu_h200.md): the peak suggests the math kernel, which materialises the attention matrix. This
script records every ``F.scaled_dot_product_attention`` call of one reconstruction (query, key, value shapes,
dtype under the precision's autocast, strides), then times each call's inputs with each backend alone
(``torch.nn.attention.sdpa_kernel``: flash, memory-efficient, cuDNN, math), median of ``--repeats``. A backend that
cannot run those inputs is reported with the reason torch gives; the math kernel is skipped (and said so) when its
attention matrix would exceed ``--math-limit-gb``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import warnings

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from focusgs_warp.bench.model import model_config, synthetic_sample  # noqa: E402
from focusgs_warp.bench.timing import time_median_ms  # noqa: E402
from focusgs_warp.model.focusgs import FocusGS  # noqa: E402
from focusgs_warp.precision import autocast  # noqa: E402
from focusgs_warp.report import write_json  # noqa: E402


def record_calls(model, sample, precision: str) -> list[dict]:
    """The distinct (shapes, dtype) of the SDPA calls of one reconstruction under ``precision``."""
    calls, seen = [], set()
    original = F.scaled_dot_product_attention

    def recording(q, k, v, *args, **kwargs):
        key = (tuple(q.shape), tuple(k.shape), str(q.dtype), q.stride(), k.stride())
        if key not in seen:
            seen.add(key)
            calls.append(dict(q=q.detach().clone(), k=k.detach().clone(), v=v.detach().clone(),
                              contiguous=q.is_contiguous() and k.is_contiguous()))
        return original(q, k, v, *args, **kwargs)

    F.scaled_dot_product_attention = recording
    try:
        with torch.no_grad(), autocast(sample.inputs.images.device, precision):
            model(sample)
    finally:
        F.scaled_dot_product_attention = original
    return calls


def time_backends(call: dict, device, repeats: int, math_limit_gb: float) -> dict:
    from torch.nn.attention import SDPBackend, sdpa_kernel

    q, k, v = call["q"], call["k"], call["v"]
    out = {}
    matrix_gb = q.shape[0] * q.shape[1] * q.shape[2] * k.shape[2] * q.element_size() / 2**30
    for name in ("FLASH_ATTENTION", "EFFICIENT_ATTENTION", "CUDNN_ATTENTION", "MATH"):
        backend = getattr(SDPBackend, name, None)
        if backend is None:
            out[name.lower()] = "not in this torch"
            continue
        if name == "MATH" and matrix_gb > math_limit_gb:
            out["math"] = f"skipped: a {matrix_gb:.1f} GB attention matrix (> --math-limit-gb)"
            continue
        with warnings.catch_warnings(record=True) as caught:  # torch says why a fused kernel was not used
            warnings.simplefilter("always")
            try:
                with sdpa_kernel([backend]):
                    t = time_median_ms(lambda: F.scaled_dot_product_attention(q, k, v), device=device, warmup=1,
                                       repeats=repeats)
                out[name.lower()] = round(t["median_ms"], 3)
            except RuntimeError:
                reasons = sorted({str(w.message).strip().replace("\n", " ")[:200] for w in caught})
                out[name.lower()] = "unavailable" + (": " + " / ".join(reasons) if reasons else "")
    t = time_median_ms(lambda: F.scaled_dot_product_attention(q, k, v), device=device, warmup=1, repeats=repeats)
    out["default"] = round(t["median_ms"], 3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--row", default="focusgs")
    ap.add_argument("--scale", default="paper")
    ap.add_argument("--resolution", default="224x400", help="HxW")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", default="fp32,bf16")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--math-limit-gb", type=float, default=20.0)
    ap.add_argument("--out", help="JSON output path")
    args = ap.parse_args(argv)
    height, width = (int(x) for x in args.resolution.split("x"))
    device = torch.device(args.device)
    rows = []
    with tempfile.TemporaryDirectory() as weights_dir:
        torch.manual_seed(0)
        model = FocusGS(model_config(args.row, args.scale, height, width, [], weights_dir)).to(device).eval()
    sample = synthetic_sample(height, width, device=device)
    print(f"{args.row} at the {args.scale} scale, {height}x{width}, on {torch.cuda.get_device_name(device) if device.type == 'cuda' else 'cpu'}")
    print("| precision | q [B, heads, L, D] | keys | dtype | flash | efficient | cudnn | math | default (ms) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for precision in args.precision.split(","):
        for call in record_calls(model, sample, precision):
            r = dict(precision=precision, q=list(call["q"].shape), k=list(call["k"].shape),
                     dtype=str(call["q"].dtype), contiguous=call["contiguous"])
            r.update(time_backends(call, device, args.repeats, args.math_limit_gb))
            rows.append(r)
            print(f"| {precision} | {r['q']} | {r['k'][2]} | {r['dtype']} | {r['flash_attention']} | "
                  f"{r['efficient_attention']} | {r['cudnn_attention']} | {r['math']} | {r['default']} |", flush=True)
            del call
    if args.out:
        write_json(args.out, dict(row=args.row, scale=args.scale, resolution=[height, width], device=str(device),
                                  rows=rows), indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
